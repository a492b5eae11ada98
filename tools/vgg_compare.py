#!/usr/bin/env python3
"""Compares two safetensors files of VGG-19 taps (f32 [C, H, W]) tap by tap.

For each tap present in both, prints the error relative to the reference's scale,
max|a - b| / max|b| (ReLU features are mostly near zero, so a per-element ratio would measure
nothing but rounding of zeros), and the relative L2 error ||a - b|| / ||b||. Exits 1 when any
tap's relative error exceeds --tol, when shapes differ or when a tap is missing.

Usage: python3 tools/vgg_compare.py ACTUAL.safetensors REFERENCE.safetensors [--tol 1e-3]
"""

import argparse
import json
import struct
import sys

import numpy as np


def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    body = data[8 + n:]
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        if t["dtype"] != "F32":
            raise ValueError(f"{path}: {name} is {t['dtype']}, expected F32")
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(body[a:b], dtype="<f4").reshape(t["shape"])
    return out


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("actual")
    p.add_argument("reference")
    p.add_argument("--tol", type=float, default=1e-3)
    args = p.parse_args(argv[1:])
    actual = read_safetensors(args.actual)
    reference = read_safetensors(args.reference)
    ok = True
    worst = 0.0
    for name, ref in reference.items():
        if name not in actual:
            print(f"{name}: missing from {args.actual}")
            ok = False
            continue
        got = actual[name].astype(np.float64)
        ref = ref.astype(np.float64)
        if got.shape != ref.shape:
            print(f"{name}: shape {list(got.shape)} vs reference {list(ref.shape)}")
            ok = False
            continue
        scale = max(np.abs(ref).max(), 1e-30)
        rel = np.abs(got - ref).max() / scale
        l2 = np.linalg.norm(got - ref) / max(np.linalg.norm(ref), 1e-30)
        worst = max(worst, rel)
        status = "ok" if rel <= args.tol else "FAIL"
        ok &= rel <= args.tol
        print(f"{name} shape={list(ref.shape)} max_rel_err={rel:.3e} rel_l2_err={l2:.3e} {status}")
    print(f"max_rel_err={worst:.3e} tol={args.tol:g} result={'ok' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
