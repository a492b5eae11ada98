"""JAX peer of `cargo bench --bench vgg`: VGG-19's convolutions (random weights, the same
layers) with ReLU and 2×2 max pools, forward to a tap and forward + input gradient from a
gradient of ones at the tap, on one NCHW float32 image, jit-compiled for the CPU. Prints one
`key=value` line per pass, tap and size; `peer=unavailable reason=...` when JAX is missing."""

import argparse
import sys
import time

# (block, convolutions, output channels) of VGG-19.
BLOCKS = [(1, 2, 64), (2, 2, 128), (3, 4, 256), (4, 4, 512), (5, 4, 512)]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="128,256")
    p.add_argument("--taps", default="relu4_1,relu5_1")
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    try:
        import jax
        import jax.numpy as jnp
        import numpy as np
    except ImportError as e:
        print(f"peer=unavailable reason=no_jax({e.name})")
        return 0

    rng = np.random.default_rng(7)
    weights, cin = [], 3
    for block, convs, cout in BLOCKS:
        for c in range(convs):
            w = rng.normal(0, (2 / (9 * cin)) ** 0.5, (cout, cin, 3, 3))
            weights.append((f"relu{block}_{c + 1}", jnp.asarray(w, jnp.float32),
                            jnp.zeros((cout,), jnp.float32)))
            cin = cout
    mean = jnp.array([103.939, 116.779, 123.68], jnp.float32)[None, :, None, None]

    def features(x, tap):
        # RGB in [0,1] to VGG's BGR 0-255 minus the mean, as vgg_preprocess_fwd.
        h = x[:, ::-1] * 255.0 - mean
        for name, w, b in weights:
            if name.endswith("_1") and name != "relu1_1":
                h = jax.lax.reduce_window(h, -jnp.inf, jax.lax.max, (1, 1, 2, 2), (1, 1, 2, 2),
                                          "VALID")
            h = jax.lax.conv_general_dilated(h, w, (1, 1), "SAME",
                                             dimension_numbers=("NCHW", "OIHW", "NCHW"))
            h = jax.nn.relu(h + b[None, :, None, None])
            if name == tap:
                return h
        raise ValueError(tap)

    for size in [int(s) for s in a.sizes.split(",")]:
        x = jnp.asarray((np.arange(size * size * 3) * 7919 % 1000 / 1000.0)
                        .reshape(1, 3, size, size), jnp.float32)
        for tap in a.taps.split(","):
            fwd = jax.jit(lambda x, tap=tap: features(x, tap))
            bwd = jax.jit(jax.grad(lambda x, tap=tap: jnp.sum(features(x, tap))))
            for pass_name, fn in [("forward", fwd), ("forward_backward", bwd)]:
                fn(x).block_until_ready()
                best = float("inf")
                for _ in range(a.repeats):
                    t0 = time.perf_counter()
                    out = fn(x).block_until_ready()
                    best = min(best, time.perf_counter() - t0)
                checksum = float(jnp.sum(out))
                print(f"pass={pass_name} tap={tap} size={size} "
                      f"peer=jax-{jax.__version__}-{jax.default_backend()} "
                      f"ms_per_image={best * 1000:.1f} checksum={checksum:.4e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
