//! GPU timestamps around every recorded kernel, summed per kernel and printed as a table.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::Duration;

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
}

/// Enabled by `STYLECITY_PROFILE=1` or `--profile`. Timing every command costs two timestamp
/// writes each, so it is off unless asked for.
pub struct Profiler {
    enabled: bool,
    period_ns: f64,
    totals: Mutex<Totals>,
}

impl Profiler {
    pub(crate) fn new(enabled: bool, period_ns: f32) -> Self {
        Profiler {
            enabled,
            period_ns: period_ns as f64,
            totals: Mutex::new(Totals::default()),
        }
    }

    /// Whether commands are being timed (profiling asked for and the queue has timestamps).
    pub fn enabled(&self) -> bool {
        self.enabled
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
    }

    pub(crate) fn record_submit(&self, host: Duration) {
        let mut t = self.lock();
        t.submits += 1;
        t.host_ns += host.as_nanos() as f64;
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
        let (submits, host_ns) = {
            let t = self.lock();
            (t.submits, t.host_ns)
        };
        let gpu_total: f64 = stats.iter().map(|(_, s)| s.total_ns).sum();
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
        out
    }

    pub(crate) fn print_at_exit(&self, device: &str) {
        if self.enabled && !self.lock().kernels.is_empty() {
            eprint!("{}", self.table(device));
        }
    }
}
