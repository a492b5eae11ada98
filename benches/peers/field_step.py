"""JAX peer of `cargo bench --bench field`: the same hash grid + MLP train step (bilinear 2D
multi-resolution hash grid, bias-free ReLU MLP with sigmoid RGB, mean squared error, Adam over
every parameter), same configuration and batch, jit-compiled for the CPU. Prints one
`key=value` line per configuration; `peer=unavailable reason=...` when JAX is missing."""

import argparse
import math
import sys
import time


def levels_of(levels, base, finest, log2_table):
    """stylecity's level schedule (src/field/encoding.rs): (resolution, offset, size, dense)."""
    scale = (math.log(finest) - math.log(base)) / (levels - 1) if levels > 1 else 0.0
    table = 1 << log2_table
    out, offset = [], 0
    for l in range(levels):
        res = max(2, int(math.floor(base * math.exp(scale * l) + 0.5)))
        vertices = res * res
        dense = vertices <= table
        size = vertices if dense else table
        out.append((res, offset, size, dense))
        offset += size
    return out, offset


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--name", default="default")
    p.add_argument("--levels", type=int, default=16)
    p.add_argument("--features", type=int, default=2)
    p.add_argument("--log2-table", type=int, default=19)
    p.add_argument("--base", type=int, default=16)
    p.add_argument("--finest", type=int, default=512)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--hidden", type=int, default=2)
    p.add_argument("--batch", type=int, default=16384)
    p.add_argument("--steps", type=int, default=10)
    a = p.parse_args()
    try:
        import jax
        import jax.numpy as jnp
        import numpy as np
    except ImportError as e:
        print(f"config={a.name} peer=unavailable reason=no_jax({e.name})")
        return 0

    levels, entries = levels_of(a.levels, a.base, a.finest, a.log2_table)
    res = jnp.array([lv[0] for lv in levels], jnp.uint32)
    offset = jnp.array([lv[1] for lv in levels], jnp.uint32)
    mask = jnp.array([lv[2] - 1 for lv in levels], jnp.uint32)
    dense = jnp.array([lv[3] for lv in levels], bool)

    rng = np.random.default_rng(1)
    in_dim = a.levels * a.features
    shapes = [(a.width, in_dim)] + [(a.width, a.width)] * (a.hidden - 1) + [(3, a.width)]
    params = {
        "grid": jnp.asarray(rng.uniform(-1e-4, 1e-4, (entries, a.features)), jnp.float32),
        "mlp": [
            jnp.asarray(rng.uniform(-1, 1, s) * math.sqrt(6 / (s[0] + s[1])), jnp.float32)
            for s in shapes
        ],
    }

    def encode(grid, uv):
        resf = res[None, :, None].astype(jnp.float32)
        pos = jnp.clip(jnp.clip(uv, 0.0, 1.0)[:, None, :] * resf - 0.5, 0.0, resf - 1.0)
        cell = jnp.minimum(jnp.floor(pos), resf - 2.0)
        f = pos - cell
        c = cell.astype(jnp.uint32)
        feats = 0.0
        for k in range(4):
            px = c[..., 0] + (k & 1)
            py = c[..., 1] + (k >> 1)
            hashed = (px ^ (py * jnp.uint32(2654435761))) & mask
            e = jnp.where(dense, py * res + px, hashed) + offset
            wx = f[..., 0] if k & 1 else 1.0 - f[..., 0]
            wy = f[..., 1] if k >> 1 else 1.0 - f[..., 1]
            feats = feats + (wx * wy)[..., None] * grid[e]
        return feats.reshape(uv.shape[0], in_dim)

    def loss_fn(params, uv, target):
        h = encode(params["grid"], uv)
        for w in params["mlp"][:-1]:
            h = jax.nn.relu(h @ w.T)
        y = jax.nn.sigmoid(h @ params["mlp"][-1].T)
        return jnp.mean((y - target) ** 2)

    lr, b1, b2, eps = 1e-2, 0.9, 0.99, 1e-15

    @jax.jit
    def step(params, m, v, t, uv, target):
        loss, g = jax.value_and_grad(loss_fn)(params, uv, target)
        m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, m, g)
        v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, v, g)
        c1, c2 = 1 - b1**t, 1 - b2**t
        params = jax.tree.map(
            lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + eps), params, m, v
        )
        return params, m, v, loss

    uv = jnp.asarray(rng.uniform(0, 1, (a.batch, 2)), jnp.float32)
    target = jnp.concatenate([uv, jnp.full((a.batch, 1), 0.5, jnp.float32)], axis=1)
    m = jax.tree.map(jnp.zeros_like, params)
    v = jax.tree.map(jnp.zeros_like, params)
    # The first step compiles, as the first dispatch JIT-compiles the kernels on lavapipe.
    params, m, v, loss = step(params, m, v, 1.0, uv, target)
    loss.block_until_ready()
    t0 = time.perf_counter()
    for t in range(a.steps):
        params, m, v, loss = step(params, m, v, float(t + 2), uv, target)
    loss.block_until_ready()
    seconds = time.perf_counter() - t0
    if not math.isfinite(float(loss)):
        print(f"config={a.name} peer=unavailable reason=non_finite_loss")
        return 1
    print(
        f"config={a.name} peer=jax-{jax.__version__}-{jax.default_backend()} "
        f"batch={a.batch} steps={a.steps} train_samples_per_s={a.steps * a.batch / seconds:.0f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
