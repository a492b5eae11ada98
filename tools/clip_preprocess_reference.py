#!/usr/bin/env python3
"""Independent reference for stylecity's CLIP preprocessing (src/clip/preprocess.rs).

OpenAI's `clip._transform` with Pillow doing the resize, as CLIP itself does: the short side to
SIZE with Image.BICUBIC (the long side int(SIZE * long / short), torchvision's Resize), a centre
crop of SIZE² (torchvision's CenterCrop, Python's round), then CLIP's mean and deviation. Each
channel is resized as a Pillow float image (mode "F"), so there is no 8-bit rounding, as in the
engine. Shares no code with it.

Needs:  pip install numpy pillow
Usage:  python3 tools/clip_preprocess_reference.py VIEW.f32 WIDTH HEIGHT SIZE
VIEW.f32 is the interleaved [HEIGHT, WIDTH, 3] RGB view (0-1) as raw little-endian float32.
Prints a JSON list: the planar [3, SIZE, SIZE] input.
"""

import json
import sys

import numpy as np
from PIL import Image

MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)


def main():
    path, width, height, size = sys.argv[1], *map(int, sys.argv[2:5])
    view = np.fromfile(path, dtype="<f4").reshape(height, width, 3)
    short, long = min(width, height), max(width, height)
    new_long = int(size * long / short)
    new_w, new_h = (size, new_long) if width <= height else (new_long, size)
    top = int(round((new_h - size) / 2.0))
    left = int(round((new_w - size) / 2.0))
    planes = []
    for c in range(3):
        im = Image.fromarray(np.ascontiguousarray(view[:, :, c]), mode="F")
        im = im.resize((new_w, new_h), Image.BICUBIC)
        plane = np.asarray(im, dtype=np.float64)[top : top + size, left : left + size]
        planes.append((plane - MEAN[c]) / STD[c])
    json.dump(np.stack(planes).ravel().tolist(), sys.stdout)


if __name__ == "__main__":
    main()
