//! What the benches share: the device and the VGG-19 weights.

use std::sync::Arc;

use stylecity::gpu::Context;
use stylecity::vgg::weights::VggWeights;

#[path = "../../tests/gpu/vgg_weights.rs"]
mod vgg_weights;

/// The device, and the real weights when cached, else VGG-shaped random ones (the speed is the
/// same), with where they came from ("cache" or "random").
pub fn setup() -> anyhow::Result<(Arc<Context>, VggWeights, &'static str)> {
    let ctx = Context::new()?;
    Ok(match VggWeights::load_default() {
        Ok(w) => (ctx, w, "cache"),
        Err(_) => (ctx, vgg_weights::random_weights(7), "random"),
    })
}
