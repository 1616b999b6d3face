"""Makes the JPEG decoding fixtures of tests/io.rs (`jpeg_pixels_are_cv2s`): small JPEGs and the
pixels cv2.imread (OpenCV's libjpeg-turbo) decodes from them, stored losslessly as PNG (RGB).

Not run by the test suite (OpenCV is not a dependency): run it once in a throwaway venv,
    python3 -m venv /tmp/cv2venv && /tmp/cv2venv/bin/pip install opencv-python-headless numpy pillow
    /tmp/cv2venv/bin/python tests/jpeg/make_fixtures.py PHOTO.jpg
from any image (the committed ones: view 0 of `vismvs-synth --views 2 --width 192 --height 128
--image-format png --seed 3 --supersampling 1`, OpenCV 5.1.0). It writes a 96x64 crop as a
baseline 4:2:0 JPEG (quality 75, Pillow's libjpeg), a progressive one (quality 90) and a 4:4:4
one (quality 95), each with `<name>.cv2.png`.
"""
import pathlib
import sys

import cv2
import numpy as np
from PIL import Image

here = pathlib.Path(__file__).resolve().parent
photo = Image.open(sys.argv[1]).convert("RGB")
w, h = photo.size
crop = photo.crop((w // 2 - 48, h // 2 - 32, w // 2 + 48, h // 2 + 32))
for name, opts in {
    "baseline_420_q75": dict(quality=75, subsampling=2),
    "progressive_420_q90": dict(quality=90, subsampling=2, progressive=True),
    "baseline_444_q95": dict(quality=95, subsampling=0),
}.items():
    jpg = here / f"{name}.jpg"
    crop.save(jpg, **opts)
    rgb = cv2.imread(str(jpg), cv2.IMREAD_COLOR)[:, :, ::-1]
    Image.fromarray(np.ascontiguousarray(rgb)).save(here / f"{name}.cv2.png")
    print(jpg.name, rgb.shape, cv2.__version__)
