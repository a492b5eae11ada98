#!/usr/bin/env python3
"""Independent CLIP reference for cross-checking stylecity's CLIP towers (src/cpu/clip.rs, and the
Vulkan kernels that follow it) and its weight loaders (src/clip/weights.rs).

Shares no code with the Rust engine. It reads CLIP weights in each layout they come in, with its
own parsers and its own name mappings:
- safetensors in OpenAI's / open_clip's state-dict naming (`visual.conv1.weight`, ...), parsed
  with numpy (the parser of tools/vgg_reference.py);
- safetensors in Hugging Face's `CLIPModel` naming (`vision_model.*`, `text_model.*`,
  `visual_projection`, `text_projection`), mapped as transformers' modeling_clip.py defines the
  modules: separate q/k/v projections, `nn.Linear` projections stored [embed, width], positions
  looked up through the `position_ids` buffer when the file carries one;
- PyTorch zip archives, OpenAI's TorchScript `ViT-B-32.pt` (a pickled module tree) and
  `torch.save`'s `.bin` of a state dict, with zipfile and a restricted pickle.Unpickler: only
  torch's tensor rebuilders, its storage classes, OrderedDict and TorchScript's module classes
  are let through; torch itself is not needed.
It runs OpenAI's CLIP architecture in float64 with numpy as the paper's CLIP (Radford et al.
2021) defines it:
- image: stride-`patch` patch embedding (no bias), class token, positional embedding, ln_pre,
  pre-LN residual blocks (multi-head attention with 64-wide heads, MLP with QuickGELU), ln_post
  on the class token, then the projection;
- text: token + positional embedding, the same blocks with a causal mask, the final layer norm,
  the row of the end-of-text token, then the projection. The end token is found as
  `argmax(ids)`, the first largest id: OpenAI's `text.argmax(dim=-1)`, and Hugging Face's own
  rule for OpenAI's vocabulary (whose end-of-text id, 49407, is the largest), whichever way a
  tokenizer pads (OpenAI with 0, Hugging Face with the end-of-text id itself).

Needs:  pip install numpy pillow (pillow for vgg_reference.py's imports)
Usage:  python3 tools/clip_reference.py WEIGHTS IMAGE.f32 TOKENS.json
WEIGHTS is a .safetensors file of either naming or a PyTorch zip archive (.pt, .bin). IMAGE.f32
is the preprocessed [3, S, S] image as raw little-endian float32, TOKENS.json a list of the
context's token ids.
Prints one JSON object: {"layout": ..., "image": [...], "text": [...]}.
"""

import io
import json
import os
import pickle
import sys
import zipfile

import numpy as np

# The one numpy safetensors parser of the tools (it shares nothing with the Rust side).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vgg_reference import read_safetensors  # noqa: E402

HEAD = 64
# OpenAI's vocabulary ends with <|startoftext|> 49406 and <|endoftext|> 49407.
END_OF_TEXT = 49407


def layer_norm(x, norm):
    w, b = norm
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + 1e-5) * w + b


def linear(x, layer):
    w, b = layer
    return x @ w.T + b


def attention(x, block, causal):
    n, width = x.shape
    q, k, v = (linear(x, block[name]) for name in ("q", "k", "v"))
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
    return linear(out, block["out"])


def tower(x, blocks, causal):
    for block in blocks:
        x = x + attention(layer_norm(x, block["ln_1"]), block, causal)
        h = linear(layer_norm(x, block["ln_2"]), block["fc"])
        h = h / (1 + np.exp(-1.702 * h))
        x = x + linear(h, block["proj"])
    return x


# The architecture's parameters, whatever the file named them:
# vision: patch [width, 3, p, p], class [width], positions [tokens, width], ln_pre, blocks,
#         ln_post, proj [width, embed] (applied as x @ proj);
# text:   tokens [vocab, width], positions [context, width], position_ids, blocks, ln_final,
#         proj [width, embed];
# block:  ln_1, q, k, v, out, ln_2, fc, proj: layer norms as (weight, bias), linears as
#         (weight [out, in], bias).


def encode_image(vision, image):
    conv = vision["patch"]
    width, _, p, _ = conv.shape
    size = image.shape[1]
    g = size // p
    # [3, g, p, g, p] -> [g, g, 3, p, p]: one row of pixels per patch, in the kernel's order.
    patches = image.reshape(3, g, p, g, p).transpose(1, 3, 0, 2, 4).reshape(g * g, -1)
    x = patches @ conv.reshape(width, -1).T
    x = np.concatenate([vision["class"][None, :], x]) + vision["positions"]
    x = layer_norm(x, vision["ln_pre"])
    x = tower(x, vision["blocks"], False)
    cls = layer_norm(x[0], vision["ln_post"])
    return cls @ vision["proj"]


def end_token(ids):
    """The pooled position: the first largest id (numpy's argmax, as torch's, takes the first)."""
    at = int(ids.argmax())
    if ids[at] == END_OF_TEXT:
        # Hugging Face's other rule (a config whose eos_token_id is not 2): the first
        # end-of-text id. With OpenAI's vocabulary the two rules are one.
        assert at == int(np.flatnonzero(ids == END_OF_TEXT)[0])
    return at


def encode_text(text, tokens):
    ids = np.asarray(tokens)
    positions = text["position_ids"][: len(ids)]
    x = text["tokens"][ids] + text["positions"][positions]
    x = tower(x, text["blocks"], True)
    x = layer_norm(x, text["ln_final"])
    return x[end_token(ids)] @ text["proj"]


def layers(t, fmt):
    """How many consecutive blocks `fmt.format(i)` names."""
    i = 0
    while fmt.format(i) in t:
        i += 1
    return i


def pairs_of(t):
    """`p` -> (`p.weight`, `p.bias`): a layer norm's or a linear's parameters."""
    return lambda p: (t[f"{p}.weight"], t[f"{p}.bias"])


def openai_model(t):
    """OpenAI's and open_clip's state dict (also what a torch archive holds)."""

    pair = pairs_of(t)

    def blocks(prefix):
        out = []
        for i in range(layers(t, prefix + ".resblocks.{}.ln_1.weight")):
            p = f"{prefix}.resblocks.{i}"
            w, b = t[f"{p}.attn.in_proj_weight"], t[f"{p}.attn.in_proj_bias"]
            width = w.shape[1]
            # torch's MultiheadAttention packs q, k and v as the rows of in_proj.
            qkv = {n: (w[j * width : (j + 1) * width], b[j * width : (j + 1) * width])
                   for j, n in enumerate(("q", "k", "v"))}
            out.append(dict(
                qkv,
                ln_1=pair(f"{p}.ln_1"),
                out=pair(f"{p}.attn.out_proj"),
                ln_2=pair(f"{p}.ln_2"),
                fc=pair(f"{p}.mlp.c_fc"),
                proj=pair(f"{p}.mlp.c_proj"),
            ))
        return out

    vision = {
        "patch": t["visual.conv1.weight"],
        "class": t["visual.class_embedding"],
        "positions": t["visual.positional_embedding"],
        "ln_pre": pair("visual.ln_pre"),
        "blocks": blocks("visual.transformer"),
        "ln_post": pair("visual.ln_post"),
        "proj": t["visual.proj"],
    }
    text = {
        "tokens": t["token_embedding.weight"],
        "positions": t["positional_embedding"],
        "position_ids": np.arange(t["positional_embedding"].shape[0]),
        "blocks": blocks("transformer"),
        "ln_final": pair("ln_final"),
        "proj": t["text_projection"],
    }
    return vision, text


def hugging_face_model(t):
    """transformers' `CLIPModel` (modeling_clip.py): `CLIPVisionTransformer` (its `pre_layrnorm`
    is spelt so), `CLIPTextTransformer`, `visual_projection` and `text_projection`."""

    pair = pairs_of(t)

    def blocks(model):
        out = []
        for i in range(layers(t, model + ".encoder.layers.{}.layer_norm1.weight")):
            p = f"{model}.encoder.layers.{i}"
            out.append({
                "ln_1": pair(f"{p}.layer_norm1"),
                "q": pair(f"{p}.self_attn.q_proj"),
                "k": pair(f"{p}.self_attn.k_proj"),
                "v": pair(f"{p}.self_attn.v_proj"),
                "out": pair(f"{p}.self_attn.out_proj"),
                "ln_2": pair(f"{p}.layer_norm2"),
                "fc": pair(f"{p}.mlp.fc1"),
                "proj": pair(f"{p}.mlp.fc2"),
            })
        return out

    def position_ids(model):
        # `CLIPTextEmbeddings` looks positions up through its `position_ids` buffer, [1, max]
        # (an arange unless a file says otherwise); newer exports leave it out.
        table = t[f"{model}.embeddings.position_embedding.weight"]
        ids = t.get(f"{model}.embeddings.position_ids")
        return np.arange(table.shape[0]) if ids is None else ids.reshape(-1).astype(np.int64)

    e = "vision_model.embeddings"
    positions = t[f"{e}.position_embedding.weight"][position_ids("vision_model")]
    vision = {
        "patch": t[f"{e}.patch_embedding.weight"],
        "class": t[f"{e}.class_embedding"],
        "positions": positions,
        "ln_pre": pair("vision_model.pre_layrnorm"),
        "blocks": blocks("vision_model"),
        "ln_post": pair("vision_model.post_layernorm"),
        # nn.Linear(width, embed, bias=False): weight [embed, width], applied as x @ weight.T.
        "proj": t["visual_projection.weight"].T,
    }
    text = {
        "tokens": t["text_model.embeddings.token_embedding.weight"],
        "positions": t["text_model.embeddings.position_embedding.weight"],
        "position_ids": position_ids("text_model"),
        "blocks": blocks("text_model"),
        "ln_final": pair("text_model.final_layer_norm"),
        "proj": t["text_projection.weight"].T,
    }
    return vision, text


# torch's storage classes, by the element type they hold.
STORAGES = {
    "HalfStorage": "<f2",
    "FloatStorage": "<f4",
    "DoubleStorage": "<f8",
    "BFloat16Storage": "bf16",
}


class Storage:
    def __init__(self, name):
        self.name = name


class Module:
    """A TorchScript module (`__torch__.…` class): BUILD fills its attributes."""


def rebuild_tensor(storage, offset, size, stride, *_requires_grad_hooks_metadata):
    """torch._utils._rebuild_tensor_v2: a strided view of a storage, in elements."""
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=tuple(size), strides=tuple(s * item for s in stride))
    return view.copy()


def rebuild_parameter(data, *_requires_grad_hooks):
    return data


class TorchUnpickler(pickle.Unpickler):
    def __init__(self, data, archive, root, order):
        super().__init__(io.BytesIO(data))
        self.archive, self.root, self.order = archive, root, order

    def find_class(self, module, name):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return rebuild_parameter
        if module == "torch" and name in STORAGES:
            return Storage(name)
        if module == "collections" and name == "OrderedDict":
            return dict
        if module.startswith("__torch__."):
            return Module
        raise pickle.UnpicklingError(f"refusing global {module}.{name}")

    def persistent_load(self, pid):
        # ('storage', StorageClass, key, location, numel): the storage is the archive's data/key.
        kind, storage, key, _location, numel = pid[:5]
        if kind != "storage" or not isinstance(storage, Storage):
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
        raw = self.archive.read(f"{self.root}data/{key}")
        dtype = STORAGES[storage.name]
        if dtype == "bf16":
            words = np.frombuffer(raw, dtype=self.order + "u2").astype(np.uint32) << 16
            values = words.view(np.float32)
        else:
            values = np.frombuffer(raw, dtype=self.order + dtype[1:])
        assert values.size == numel, f"storage {key}: {values.size} elements, not {numel}"
        return values


def flatten(value, prefix, out):
    """A TorchScript module tree's tensors by their dotted state-dict paths."""
    if isinstance(value, np.ndarray):
        out[prefix] = value
    elif isinstance(value, Module):
        for name, child in vars(value).items():
            flatten(child, f"{prefix}.{name}" if prefix else name, out)
    return out


def read_torch_zip(data):
    """A PyTorch zip archive's state dict, and which kind of archive it was."""
    archive = zipfile.ZipFile(io.BytesIO(data))
    pkl = [n for n in archive.namelist() if n.endswith("data.pkl") and n.count("/") == 1]
    if len(pkl) != 1:
        raise ValueError("not a torch zip archive: no ARCHIVE/data.pkl")
    root = pkl[0][: -len("data.pkl")]
    order = "<"
    if f"{root}byteorder" in archive.namelist():
        order = "<" if archive.read(f"{root}byteorder").strip() == b"little" else ">"
    obj = TorchUnpickler(archive.read(pkl[0]), archive, root, order).load()
    if isinstance(obj, Module):
        return flatten(obj, "", {}), "torchscript"
    if isinstance(obj, dict):
        return obj, "torch.save state dict"
    raise ValueError(f"a torch archive of a {type(obj).__name__}, not a module or a state dict")


def read_model(path):
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] == b"PK\x03\x04":
        tensors, layout = read_torch_zip(data)
        model = openai_model
    else:
        tensors, _ = read_safetensors(data)
        if "vision_model.embeddings.patch_embedding.weight" in tensors:
            model, layout = hugging_face_model, "hugging face safetensors"
        else:
            model, layout = openai_model, "openai safetensors"
    t = {name: np.asarray(a).astype(np.float64) if np.asarray(a).dtype.kind == "f" else a
         for name, a in tensors.items()}
    return model(t), layout


def main():
    weights, image, tokens = sys.argv[1:4]
    (vision, text), layout = read_model(weights)
    img = np.fromfile(image, dtype="<f4").astype(np.float64)
    size = int(round((img.size / 3) ** 0.5))
    img = img.reshape(3, size, size)
    with open(tokens) as f:
        ids = json.load(f)
    print(json.dumps({
        "layout": layout,
        "image": encode_image(vision, img).tolist(),
        "text": encode_text(text, ids).tolist(),
    }))


if __name__ == "__main__":
    main()
