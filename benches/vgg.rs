//! VGG-19 on this device: forward, and forward + input-gradient backward, to relu4_1 and relu5_1
//! at 128² and 256² (512² too with `VGG_BENCH_512=1`; about 3 minutes on lavapipe).
//! `cargo bench --bench vgg` prints one `key=value` line per configuration: ms per image and
//! GFLOP/s of the convolutions (2 FLOPs per multiply-add; the backward pass costs as much again).
//! Uses the real weights when cached, else VGG-shaped random ones (the speed is the same).
//! Each line ends with the JAX peer's ms for the same pass (`benches/peers/vgg_passes.py`, run
//! first in the same process) and the ratio of the speeds.

use std::time::Instant;

use stylecity::gpu::Context;
use stylecity::vgg::net::{conv_flops, Activations, Network, Tap};

mod common;
#[path = "common/peer.rs"]
mod peer;

/// One forward (and, with `backward`, the input gradient from a gradient of ones at the tap);
/// returns the seconds taken and a checksum that consumes the results.
fn run(
    ctx: &std::sync::Arc<Context>,
    net: &Network,
    acts: &Activations,
    tap: Tap,
    backward: bool,
) -> anyhow::Result<(f64, f64)> {
    let t = Instant::now();
    ctx.submit(|rec| {
        net.forward(rec, acts)?;
        if backward {
            let g = acts.grad(tap)?;
            rec.fill_buffer(g, 0, acts.shape(tap)?.bytes(), 1.0f32.to_bits())?;
            net.backward(rec, acts, &[tap])?;
        }
        Ok(())
    })?;
    let seconds = t.elapsed().as_secs_f64();
    let out: Vec<f32> = if backward {
        ctx.readback(acts.grad_rgb(), 0, (acts.width * acts.height * 3) as usize)?
    } else {
        ctx.readback(acts.tap(tap)?, 0, acts.shape(tap)?.len())?
    };
    let sum: f64 = out.iter().map(|&v| v as f64).sum();
    anyhow::ensure!(sum.is_finite(), "non-finite result");
    Ok((seconds, sum))
}

fn main() -> anyhow::Result<()> {
    let mut sizes = vec![128u32, 256];
    if std::env::var_os("VGG_BENCH_512").is_some() {
        sizes.push(512);
    }
    let list: Vec<String> = sizes.iter().map(|s| s.to_string()).collect();
    let peer = peer::run("vgg_passes.py", &[format!("--sizes={}", list.join(","))]);
    let (ctx, weights, source) = common::setup()?;
    let net = Network::new(&ctx, &weights)?;
    // JIT-compile every kernel once on a tiny image, outside the timings.
    let warm = Activations::new(&net, 1, 16, 16, &[Tap::Relu5_1], true)?;
    run(&ctx, &net, &warm, Tap::Relu5_1, true)?;
    for &size in &sizes {
        for tap in [Tap::Relu4_1, Tap::Relu5_1] {
            let acts = Activations::new(&net, 1, size, size, &[tap], true)?;
            let rgb: Vec<f32> = (0..size * size * 3)
                .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
                .collect();
            ctx.upload(acts.rgb(), 0, &rgb)?;
            let flops = conv_flops(&weights, size, size, tap.stages());
            for backward in [false, true] {
                // The kernel of each convolution pass, in the order they run.
                let mut kernels: Vec<&str> = (0..13)
                    .filter_map(|c| acts.conv_kernel(c, false))
                    .map(|k| k.name())
                    .collect();
                if backward {
                    let back = (0..13).rev().filter_map(|c| acts.conv_kernel(c, true));
                    kernels.extend(back.map(|k| k.name()));
                }
                let (seconds, checksum) = run(&ctx, &net, &acts, tap, backward)?;
                let total = if backward { 2.0 * flops } else { flops };
                let pass = if backward {
                    "forward_backward"
                } else {
                    "forward"
                };
                let (tap_name, size_name) = (tap.to_string(), size.to_string());
                let key = [("pass", pass), ("tap", &tap_name), ("size", &size_name)];
                let ms = seconds * 1000.0;
                println!(
                    "pass={pass} tap={tap} size={size} weights={source} ms_per_image={ms:.1} gflop={:.2} gflop_per_s={:.2} checksum={checksum:.4e} {} conv_kernels={}",
                    total / 1e9,
                    total / seconds / 1e9,
                    peer::report(&peer, &key, "ms_per_image", ms, false),
                    kernels.join("/"),
                );
            }
        }
    }
    Ok(())
}
