//! What the benches share: the device and the VGG-19 weights.

use std::sync::Arc;

use stylecity::gpu::{Context, ContextOptions};
use stylecity::vgg::weights::VggWeights;

#[path = "../../tests/gpu/vgg_weights.rs"]
mod vgg_weights;

/// The device, and the real weights when cached, else VGG-shaped random ones (the speed is the
/// same), with where they came from ("cache" or "random"). The device measures its kernel
/// choices as the CLI does (into the benches' own folder under `target/`), so that the benches
/// time what a run would run; activations measure when made, outside the timings.
pub fn setup() -> anyhow::Result<(Arc<Context>, VggWeights, &'static str)> {
    let ctx = Context::with_options(ContextOptions {
        tuning: Some(std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("tuning")),
        ..ContextOptions::from_env()
    })?;
    Ok(match VggWeights::load_default() {
        Ok(w) => (ctx, w, "cache"),
        Err(_) => (ctx, vgg_weights::random_weights(7), "random"),
    })
}
