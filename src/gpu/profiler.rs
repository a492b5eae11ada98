//! GPU timestamps around every recorded kernel, summed per kernel and printed as a table.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Totals for one kernel (or copy) name.
#[derive(Clone, Copy, Debug, Default)]
pub struct KernelStat {
    /// Number of timed commands with this name.
    pub calls: u64,
    /// GPU time summed over all calls, in nanoseconds.
    pub total_ns: f64,
    /// Shortest single call, in nanoseconds.
    pub min_ns: f64,
    /// Longest single call, in nanoseconds.
    pub max_ns: f64,
}

#[derive(Default)]
struct Totals {
    kernels: HashMap<&'static str, KernelStat>,
    submits: u64,
    host_ns: f64,
    gpu_ns: f64,
    spans: Vec<Span>,
}

/// A stretch of a run from a [`Profiler::mark`] to its [`Profiler::span`].
#[derive(Clone, Copy, Debug)]
struct Span {
    name: &'static str,
    wall_ns: f64,
    gpu_ns: f64,
    host_ns: f64,
    submits: u64,
}

/// Where the totals stood at a moment, to time what follows it ([`Profiler::span`]).
#[derive(Clone, Copy, Debug)]
pub struct Mark {
    at: Instant,
    gpu_ns: f64,
    host_ns: f64,
    submits: u64,
}

impl Mark {
    /// Wall time since the mark.
    pub fn elapsed(&self) -> Duration {
        self.at.elapsed()
    }
}

/// Enabled by `STYLECITY_PROFILE=1` or `--profile`. Timing every command costs two timestamp
/// writes each, so it is off unless asked for.
pub struct Profiler {
    enabled: bool,
    /// Sections that run work the table should not count (kernel measurements), open now.
    paused: AtomicU32,
    period_ns: f64,
    totals: Mutex<Totals>,
}

impl Profiler {
    pub(crate) fn new(enabled: bool, period_ns: f32) -> Self {
        Profiler {
            enabled,
            paused: AtomicU32::new(0),
            period_ns: period_ns as f64,
            totals: Mutex::new(Totals::default()),
        }
    }

    /// Whether commands are being timed (profiling asked for and the queue has timestamps).
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Whether submissions are timed now: [`Profiler::enabled`], outside [`Profiler::paused`].
    pub(crate) fn recording(&self) -> bool {
        self.enabled && self.paused.load(Ordering::SeqCst) == 0
    }

    /// Runs `f` with its submissions untimed and uncounted: a kernel measurement's dispatches
    /// are not the run's work, and timestamps around each would tilt the measurement against
    /// kernels of several dispatches. Its wall time still falls in the stage around it. The
    /// pause is the context's: another thread's submissions started meanwhile go uncounted
    /// too (the engine submits from one thread).
    pub(crate) fn paused<T>(&self, f: impl FnOnce() -> T) -> T {
        struct Resume<'a>(&'a AtomicU32);
        impl Drop for Resume<'_> {
            fn drop(&mut self) {
                self.0.fetch_sub(1, Ordering::SeqCst);
            }
        }
        self.paused.fetch_add(1, Ordering::SeqCst);
        let _resume = Resume(&self.paused);
        f()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Totals> {
        self.totals.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn record_ticks(&self, label: &'static str, start: u64, end: u64) {
        let ns = end.saturating_sub(start) as f64 * self.period_ns;
        let mut t = self.lock();
        let s = t.kernels.entry(label).or_insert(KernelStat {
            min_ns: f64::INFINITY,
            ..Default::default()
        });
        s.calls += 1;
        s.total_ns += ns;
        s.min_ns = s.min_ns.min(ns);
        s.max_ns = s.max_ns.max(ns);
        t.gpu_ns += ns;
    }

    pub(crate) fn record_submit(&self, host: Duration) {
        let mut t = self.lock();
        t.submits += 1;
        t.host_ns += host.as_nanos() as f64;
    }

    /// The totals now, for a later [`Profiler::span`].
    pub fn mark(&self) -> Mark {
        let t = self.lock();
        Mark {
            at: Instant::now(),
            gpu_ns: t.gpu_ns,
            host_ns: t.host_ns,
            submits: t.submits,
        }
    }

    /// Keeps, for the table, what the run did since `since` under `name` (a stage): wall time,
    /// GPU time, submits' host time, and so the time spent between submits. Nothing when
    /// profiling is off.
    pub fn span(&self, name: &'static str, since: Mark) {
        if !self.enabled {
            return;
        }
        let wall_ns = since.at.elapsed().as_nanos() as f64;
        let mut t = self.lock();
        let span = Span {
            name,
            wall_ns,
            gpu_ns: t.gpu_ns - since.gpu_ns,
            host_ns: t.host_ns - since.host_ns,
            submits: t.submits - since.submits,
        };
        t.spans.push(span);
    }

    /// Per-kernel totals, the most expensive first.
    pub fn stats(&self) -> Vec<(&'static str, KernelStat)> {
        let mut v: Vec<_> = self.lock().kernels.iter().map(|(k, s)| (*k, *s)).collect();
        v.sort_by(|a, b| b.1.total_ns.total_cmp(&a.1.total_ns).then(a.0.cmp(b.0)));
        v
    }

    /// Forgets every total gathered so far, so that a later table covers only what follows.
    pub fn reset(&self) {
        *self.lock() = Totals::default();
    }

    /// The table `STYLECITY_PROFILE=1` prints at exit.
    pub fn table(&self, device: &str) -> String {
        let stats = self.stats();
        let (submits, host_ns, gpu_total, spans) = {
            let t = self.lock();
            (t.submits, t.host_ns, t.gpu_ns, t.spans.clone())
        };
        let mut out = String::new();
        let _ = writeln!(
            out,
            "stylecity profile: {device}, GPU timestamps per command"
        );
        let _ = writeln!(
            out,
            "{:<28} {:>8} {:>11} {:>11} {:>11} {:>11} {:>6}",
            "kernel", "calls", "total ms", "mean us", "min us", "max us", "share"
        );
        for (name, s) in &stats {
            let _ = writeln!(
                out,
                "{:<28} {:>8} {:>11.3} {:>11.1} {:>11.1} {:>11.1} {:>5.1}%",
                name,
                s.calls,
                s.total_ns / 1e6,
                s.total_ns / 1e3 / s.calls as f64,
                s.min_ns / 1e3,
                s.max_ns / 1e3,
                100.0 * s.total_ns / gpu_total.max(1.0)
            );
        }
        let _ = writeln!(
            out,
            "{:<28} {:>8} {:>11.3}   (host time from first record to fence, all submits)",
            "submits",
            submits,
            host_ns / 1e6
        );
        if !spans.is_empty() {
            // Record-to-fence minus GPU time is the submits' own overhead; wall minus
            // record-to-fence is the host's work between submits.
            let _ = writeln!(
                out,
                "{:<28} {:>8} {:>11} {:>11} {:>11} {:>11} {:>6}",
                "stage", "submits", "wall ms", "GPU ms", "fence ms", "between ms", "host"
            );
            for s in &spans {
                // The submits' overhead plus the time between them.
                let host = (s.wall_ns - s.gpu_ns).max(0.0);
                let _ = writeln!(
                    out,
                    "{:<28} {:>8} {:>11.1} {:>11.1} {:>11.1} {:>11.1} {:>5.1}%",
                    s.name,
                    s.submits,
                    s.wall_ns / 1e6,
                    s.gpu_ns / 1e6,
                    s.host_ns / 1e6,
                    (s.wall_ns - s.host_ns) / 1e6,
                    100.0 * host / s.wall_ns.max(1.0)
                );
            }
        }
        out
    }

    pub(crate) fn print_at_exit(&self, device: &str) {
        if self.enabled && !self.lock().kernels.is_empty() {
            eprint!("{}", self.table(device));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_span_splits_its_wall_time_into_gpu_fence_and_between_submits() {
        let p = Profiler::new(true, 1.0);
        p.record_ticks("before", 0, 5_000_000);
        let m = p.mark();
        // One submit: 1 ms of GPU time inside 3 ms from record to fence.
        p.record_ticks("k", 0, 1_000_000);
        p.record_submit(Duration::from_millis(3));
        std::thread::sleep(Duration::from_millis(20));
        p.span("stylize", m);
        let table = p.table("dev");
        let row = table
            .lines()
            .find(|l| l.starts_with("stylize"))
            .unwrap_or_else(|| panic!("{table}"));
        let f: Vec<f64> = row
            .split_whitespace()
            .skip(1)
            .map(|v| v.trim_end_matches('%').parse().unwrap())
            .collect();
        // submits, wall, GPU (the kernel before the mark is not in it), fence, between, host.
        assert_eq!((f[0], f[2], f[3]), (1.0, 1.0, 3.0), "{row}");
        assert!(f[1] >= 20.0 && (f[4] - (f[1] - 3.0)).abs() < 0.11, "{row}");
        assert!((f[5] - 100.0 * (f[1] - 1.0) / f[1]).abs() < 0.11, "{row}");
        // Off, it keeps nothing.
        let off = Profiler::new(false, 1.0);
        off.span("stylize", off.mark());
        assert!(off.lock().spans.is_empty());
    }
}
