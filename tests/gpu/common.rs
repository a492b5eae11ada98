//! The kernel test harness: a validated context per test, seeded inputs, tolerant comparison, a
//! finite-difference gradient checker, random and real VGG-19 weights, and golden images.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::gpu::{Context, ContextOptions};
use stylecity::vgg::weights::VggWeights;

// Its own file, so that the benches share it.
#[path = "vgg_weights.rs"]
mod vgg_weights;
pub use vgg_weights::random_weights;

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
    validated(ContextOptions::from_env())
}

/// A context from `options` with the validation layers forced on.
fn validated(options: ContextOptions) -> Gpu {
    let options = ContextOptions {
        validation: true,
        ..options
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
/// of the difference; large ones keep float rounding out of it. Where a kink lies within the
/// step all the same, the gradient at `x` is the slope on `x`'s side of it: an element whose
/// central difference is off, whose two one-sided differences disagree, and one of which
/// matches the gradient and stays put when its step halves counts as a kink, and is compared
/// with that side. At most 1 % of the elements, or 2 if that is more, may be one.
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
    let mut kinks = 0usize;
    let mut probe = x.to_vec();
    let at = f(x);
    for i in 0..x.len() {
        let h = step.max(x[i].abs() * step);
        // The difference quotient from x to x + s (s of either sign).
        let mut slope = |s: f32| {
            probe[i] = x[i] + s;
            let d = (f(&probe) - at) / ((x[i] + s) as f64 - x[i] as f64);
            probe[i] = x[i];
            d
        };
        let (ahead, behind) = (slope(h), slope(-h));
        let central = (ahead + behind) / 2.0;
        let g = grad[i] as f64;
        let agree = |a: f64, b: f64| (a - b).abs() <= tol.abs + tol.rel * a.abs().max(b.abs());
        // A kink: the two sides' slopes differ, and on one of them the slope stays put when
        // the step halves (the slope of a side that crosses the kink moves) and is the gradient.
        let kink = !agree(g, central) && !agree(ahead, behind);
        let side = [(h, ahead), (-h, behind)]
            .into_iter()
            .filter(|_| kink)
            .find(|&(s, d)| {
                let half = slope(s / 2.0);
                agree(d, half) && agree(g, d) && agree(g, half)
            })
            .map(|(_, d)| d);
        kinks += side.is_some() as usize;
        fd.push(side.unwrap_or(central) as f32);
    }
    let allowed = (x.len() / 100).max(2);
    assert!(
        kinks <= allowed,
        "{what}: {kinks}/{} elements have a kink within the step (at most {allowed} may): a \
         smaller step, or the gradient is wrong",
        x.len()
    );
    assert_close(what, grad, &fd, tol);
}

/// The real weights from the cache, for the tests marked
/// `#[cfg_attr(not(ci), ignore = "needs the real VGG-19 weights ...")]`: they run on CI (`CI=true`
/// when building, see `build.rs`), where a missing cache fails them, and are ignored elsewhere
/// unless asked for (`cargo test -- --ignored`).
pub fn real_weights() -> VggWeights {
    let path = stylecity::vgg::weights::default_cache_path().unwrap();
    assert!(
        path.is_file(),
        "this test needs the real VGG-19 weights at {} (run `stylecity weights fetch`)",
        path.display()
    );
    VggWeights::load_default().unwrap()
}

/// Compares `actual` with the golden PNG `tests/golden/NAME.png` by the mean and the 99th
/// percentile of the per-pixel error (mean over channels, 0-255). `BLESS=1` rewrites the golden
/// file; on failure the actual image and a diff go to `target/test-output/`.
pub fn check_golden_image(name: &str, actual: &image::RgbImage) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let golden_path = root.join("tests/golden").join(format!("{name}.png"));
    if std::env::var_os("BLESS").is_some() {
        std::fs::create_dir_all(golden_path.parent().expect("folder")).expect("mkdir");
        actual.save(&golden_path).expect("write golden");
        println!("blessed {}", golden_path.display());
        return;
    }
    let golden = image::open(&golden_path)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (run with BLESS=1 to create it)",
                golden_path.display()
            )
        })
        .to_rgb8();
    assert_eq!(golden.dimensions(), actual.dimensions());
    let mut errors: Vec<f32> = golden
        .pixels()
        .zip(actual.pixels())
        .map(|(a, b)| {
            (0..3)
                .map(|k| (a[k] as f32 - b[k] as f32).abs())
                .sum::<f32>()
                / 3.0
        })
        .collect();
    let mean = errors.iter().sum::<f32>() / errors.len() as f32;
    errors.sort_by(f32::total_cmp);
    let p99 = errors[errors.len() * 99 / 100];
    if mean > 1.0 || p99 > 8.0 {
        let out = root.join("target/test-output");
        std::fs::create_dir_all(&out).expect("mkdir");
        actual
            .save(out.join(format!("{name}-actual.png")))
            .expect("write");
        let diff = image::RgbImage::from_fn(actual.width(), actual.height(), |x, y| {
            let (a, b) = (actual.get_pixel(x, y), golden.get_pixel(x, y));
            image::Rgb(std::array::from_fn(|k| {
                a[k].abs_diff(b[k]).saturating_mul(4)
            }))
        });
        diff.save(out.join(format!("{name}-diff.png")))
            .expect("write");
        panic!(
            "{name}: mean error {mean:.2}, p99 {p99:.1} (images in {})",
            out.display()
        );
    }
}

/// Like [`gpu`], measuring its kernel choices and caching them in `dir`, and with `profile`
/// timing every kernel too.
pub fn gpu_tuned(dir: &std::path::Path, profile: bool) -> Gpu {
    validated(ContextOptions {
        tuning: Some(dir.to_path_buf()),
        profile,
        ..ContextOptions::from_env()
    })
}

/// Like [`gpu`], with kernel timing on as well.
pub fn gpu_profiled() -> Gpu {
    validated(ContextOptions {
        profile: true,
        ..ContextOptions::from_env()
    })
}
