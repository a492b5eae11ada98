#!/usr/bin/env python3
"""Independent CLIP reference for cross-checking stylecity's CLIP towers (src/cpu/clip.rs, and the
Vulkan kernels that follow it).

Shares no code with the Rust engine: it parses the safetensors file with numpy (the parser of
tools/vgg_reference.py), and runs OpenAI's
CLIP architecture in float64 with numpy as the paper's CLIP (Radford et al. 2021) defines it:
- image: stride-`patch` patch embedding (no bias), class token, positional embedding, ln_pre,
  pre-LN residual blocks (multi-head attention with 64-wide heads, MLP with QuickGELU), ln_post
  on the class token, `@ visual.proj`;
- text: token + positional embedding, the same blocks with a causal mask, ln_final, the row of
  the end-of-text token (the largest id), `@ text_projection`.

Needs:  pip install numpy pillow (pillow for vgg_reference.py's imports)
Usage:  python3 tools/clip_reference.py WEIGHTS.safetensors IMAGE.f32 TOKENS.json
IMAGE.f32 is the preprocessed [3, S, S] image as raw little-endian float32, TOKENS.json a list of
the context's token ids.
Prints one JSON object: {"image": [...], "text": [...]}.
"""

import json
import os
import sys

import numpy as np

# The one numpy safetensors parser of the tools (it shares nothing with the Rust side).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vgg_reference import read_safetensors  # noqa: E402

HEAD = 64


def layer_norm(x, w, b):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + 1e-5) * w + b


def attention(x, wq, bq, wo, bo, causal):
    n, width = x.shape
    qkv = x @ wq.T + bq
    q, k, v = qkv[:, :width], qkv[:, width : 2 * width], qkv[:, 2 * width :]
    heads = width // HEAD
    out = np.zeros_like(x)
    for h in range(heads):
        s = slice(h * HEAD, (h + 1) * HEAD)
        scores = q[:, s] @ k[:, s].T / np.sqrt(HEAD)
        if causal:
            scores = scores + np.triu(np.full((n, n), -np.inf), 1)
        scores = np.exp(scores - scores.max(-1, keepdims=True))
        scores /= scores.sum(-1, keepdims=True)
        out[:, s] = scores @ v[:, s]
    return out @ wo.T + bo


def tower(x, t, prefix, causal):
    i = 0
    while f"{prefix}.resblocks.{i}.ln_1.weight" in t:
        p = f"{prefix}.resblocks.{i}"
        h = layer_norm(x, t[f"{p}.ln_1.weight"], t[f"{p}.ln_1.bias"])
        x = x + attention(
            h,
            t[f"{p}.attn.in_proj_weight"],
            t[f"{p}.attn.in_proj_bias"],
            t[f"{p}.attn.out_proj.weight"],
            t[f"{p}.attn.out_proj.bias"],
            causal,
        )
        h = layer_norm(x, t[f"{p}.ln_2.weight"], t[f"{p}.ln_2.bias"])
        h = h @ t[f"{p}.mlp.c_fc.weight"].T + t[f"{p}.mlp.c_fc.bias"]
        h = h / (1 + np.exp(-1.702 * h))
        x = x + h @ t[f"{p}.mlp.c_proj.weight"].T + t[f"{p}.mlp.c_proj.bias"]
        i += 1
    return x


def encode_image(t, image):
    conv = t["visual.conv1.weight"]
    width, _, p, _ = conv.shape
    size = image.shape[1]
    g = size // p
    # [3, g, p, g, p] -> [g, g, 3, p, p]: one row of pixels per patch, in the kernel's order.
    patches = image.reshape(3, g, p, g, p).transpose(1, 3, 0, 2, 4).reshape(g * g, -1)
    x = patches @ conv.reshape(width, -1).T
    x = np.concatenate([t["visual.class_embedding"][None, :], x]) + t["visual.positional_embedding"]
    x = layer_norm(x, t["visual.ln_pre.weight"], t["visual.ln_pre.bias"])
    x = tower(x, t, "visual.transformer", False)
    cls = layer_norm(x[0], t["visual.ln_post.weight"], t["visual.ln_post.bias"])
    return cls @ t["visual.proj"]


def encode_text(t, tokens):
    tokens = np.asarray(tokens)
    x = t["token_embedding.weight"][tokens] + t["positional_embedding"]
    x = tower(x, t, "transformer", True)
    x = layer_norm(x, t["ln_final.weight"], t["ln_final.bias"])
    return x[tokens.argmax()] @ t["text_projection"]


def main():
    weights, image, tokens = sys.argv[1:4]
    with open(weights, "rb") as f:
        tensors, _ = read_safetensors(f.read())
    t = {name: a.astype(np.float64) for name, a in tensors.items()}
    img = np.fromfile(image, dtype="<f4").astype(np.float64)
    size = int(round((img.size / 3) ** 0.5))
    img = img.reshape(3, size, size)
    with open(tokens) as f:
        ids = json.load(f)
    print(json.dumps({"image": encode_image(t, img).tolist(), "text": encode_text(t, ids).tolist()}))


if __name__ == "__main__":
    main()
