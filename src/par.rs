//! Data parallelism on the CPU: the one way the CPU stages spread independent work over the
//! machine's cores.

/// Fills `out[i] = f(i)` for every index, the indices split into one contiguous run per core;
/// the result does not depend on the number of cores.
pub fn fill<T: Send>(out: &mut [T], f: impl Fn(usize) -> T + Sync) {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = out.len().div_ceil(threads).max(1);
    let f = &f;
    std::thread::scope(|scope| {
        for (run, part) in out.chunks_mut(per).enumerate() {
            scope.spawn(move || {
                for (i, x) in part.iter_mut().enumerate() {
                    *x = f(run * per + i);
                }
            });
        }
    });
}

#[cfg(test)]
mod tests {
    #[test]
    fn fill_writes_every_index_once() {
        for n in [0, 1, 2, 3, 17, 1000] {
            let mut out = vec![usize::MAX; n];
            super::fill(&mut out, |i| i * 3);
            assert_eq!(out, (0..n).map(|i| i * 3).collect::<Vec<_>>());
        }
    }
}
