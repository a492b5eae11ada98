//! The kernel test harness: a validated context per test, seeded inputs, tolerant comparison and
//! a finite-difference gradient checker.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::gpu::{Context, ContextOptions};

/// A context with the validation layers on. Dropping it fails the test if the layer reported any
/// error, so no test can forget to check.
pub struct Gpu {
    pub ctx: Arc<Context>,
    expected_errors: u64,
}

impl std::ops::Deref for Gpu {
    type Target = Arc<Context>;
    fn deref(&self) -> &Arc<Context> {
        &self.ctx
    }
}

impl Gpu {
    /// Lets a test that misuses the API on purpose account for the errors it caused.
    pub fn expect_errors(&mut self, n: u64) {
        self.expected_errors += n;
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return;
        }
        let errors = self.ctx.validation_errors();
        assert_eq!(
            errors,
            self.expected_errors,
            "validation errors: {:#?}",
            self.ctx.validation_messages()
        );
    }
}

pub fn gpu() -> Gpu {
    let options = ContextOptions {
        validation: true,
        ..ContextOptions::from_env()
    };
    let ctx = Context::with_options(options).expect("open a Vulkan device with validation");
    assert!(ctx.validation_enabled());
    Gpu {
        ctx,
        expected_errors: 0,
    }
}

/// The awkward sizes every kernel is tried on.
pub const AWKWARD: &[usize] = &[1, 7, 255, 257, 4099];

pub fn random_f32(seed: u64, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.gen_range(lo..hi)).collect()
}

/// Absolute and relative tolerance; an element passes when |a-e| <= abs + rel*|e|.
#[derive(Clone, Copy, Debug)]
pub struct Tol {
    pub abs: f64,
    pub rel: f64,
}

impl Tol {
    pub const F32: Tol = Tol {
        abs: 1e-6,
        rel: 1e-5,
    };

    /// Widens the tolerance for results summed over `terms` products (rounding grows with it).
    pub fn summing(self, terms: usize) -> Tol {
        let f = (terms as f64).sqrt().max(1.0);
        Tol {
            abs: self.abs * f,
            rel: self.rel * f,
        }
    }
}

/// Compares element-wise; NaN or Inf anywhere fails. Reports the worst element and the count.
pub fn assert_close(what: &str, actual: &[f32], expected: &[f32], tol: Tol) {
    assert_eq!(actual.len(), expected.len(), "{what}: length differs");
    let mut bad = 0usize;
    let mut worst: Option<(usize, f64)> = None;
    for (i, (&a, &e)) in actual.iter().zip(expected).enumerate() {
        assert!(a.is_finite(), "{what}[{i}] = {a} is not finite");
        assert!(e.is_finite(), "{what}: reference [{i}] = {e} is not finite");
        let err = (a as f64 - e as f64).abs();
        let allowed = tol.abs + tol.rel * (e as f64).abs();
        if err > allowed {
            bad += 1;
        }
        let ratio = err / allowed;
        if worst.is_none_or(|(_, r)| ratio > r) {
            worst = Some((i, ratio));
        }
    }
    if bad > 0 {
        let (i, r) = worst.expect("non-empty");
        panic!(
            "{what}: {bad}/{} elements outside {tol:?}; worst [{i}] actual {} expected {} ({r:.1}x the tolerance)",
            actual.len(),
            actual[i],
            expected[i]
        );
    }
}

/// Checks an analytic gradient against central differences of `f` (evaluated in f64) at `x`,
/// with steps of `step` (relative to |x| where that is larger). Small steps keep ReLU kinks out
/// of the difference; large ones keep float rounding out of it.
pub fn check_gradient(
    what: &str,
    f: impl Fn(&[f32]) -> f64,
    x: &[f32],
    grad: &[f32],
    step: f32,
    tol: Tol,
) {
    assert_eq!(x.len(), grad.len(), "{what}: gradient length");
    let mut fd = Vec::with_capacity(x.len());
    let mut probe = x.to_vec();
    for i in 0..x.len() {
        let h = step.max(x[i].abs() * step);
        probe[i] = x[i] + h;
        let up = f(&probe);
        probe[i] = x[i] - h;
        let down = f(&probe);
        probe[i] = x[i];
        let actual_h = ((x[i] + h) as f64 - (x[i] - h) as f64) / 2.0;
        fd.push(((up - down) / (2.0 * actual_h)) as f32);
    }
    assert_close(what, grad, &fd, tol);
}

/// The real weights, or `None` (with a note) off CI when they have not been fetched.
pub fn real_weights() -> Option<stylecity::vgg::weights::VggWeights> {
    let path = stylecity::vgg::weights::default_cache_path().unwrap();
    if !path.is_file() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI fetches the weights before the tests; {} is missing",
            path.display()
        );
        println!(
            "skipped: no cache at {} (run `stylecity weights fetch`)",
            path.display()
        );
        return None;
    }
    Some(stylecity::vgg::weights::VggWeights::load_default().unwrap())
}

/// Like [`gpu`], with kernel timing on as well.
pub fn gpu_profiled() -> Gpu {
    let options = ContextOptions {
        validation: true,
        profile: true,
        ..ContextOptions::from_env()
    };
    let ctx = Context::with_options(options).expect("open a Vulkan device with validation");
    assert!(ctx.validation_enabled());
    Gpu {
        ctx,
        expected_errors: 0,
    }
}
