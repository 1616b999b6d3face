"""MAT-files written by SciPy's savemat for the round trip of the Rust reader (src/io/mat.rs,
tests/mat.rs): the same variables with and without compression, and a manifest of their values.

  mat_fixtures.py --out DIR
      DIR/plain.mat (do_compression=False), DIR/compressed.mat (do_compression=True) and
      DIR/manifest.json: per numeric variable its class, logical flag, dimensions and values in
      C order of the indices (`a[i, j, k]` with the last index fastest), so that the reader's index
      order is checked, not only its values; and the names of the variables it must skip.
"""
import argparse
import json
import os

import numpy as np
from scipy.io import savemat


def variables(rng):
    return {
        "BB": rng.normal(0, 100, (2, 3)),
        "Res": np.array([[0.2]]),
        "P": rng.normal(size=(1, 4)),
        "Pcol": rng.normal(size=(4, 1)),
        "ObsMask": rng.random((5, 4, 3)) < 0.5,
        "u8": rng.integers(0, 256, (2, 3, 2), dtype=np.uint8),
        "i8": rng.integers(-128, 128, (3,), dtype=np.int8).reshape(1, 3),
        "i16": rng.integers(-30000, 30000, (2, 2), dtype=np.int16),
        "u16": rng.integers(0, 65535, (2, 2), dtype=np.uint16),
        "i32": rng.integers(-(2**31), 2**31 - 1, (3, 2), dtype=np.int32),
        "u32": rng.integers(0, 2**32 - 1, (2, 1), dtype=np.uint32),
        "i64": np.array([[-(2**40), 2**40 + 3]], dtype=np.int64),
        "f32": rng.normal(size=(2, 2)).astype(np.float32),
        "big": rng.normal(size=(7, 9, 11)),
        "empty": np.zeros((0, 3)),
    }


SKIPPED = {"text": "hello", "record": {"a": 1.0}, "cells": np.array([1.0, "x"], dtype=object)}

CLASSES = {
    "float64": "double", "float32": "single", "int8": "int8", "uint8": "uint8",
    "int16": "int16", "uint16": "uint16", "int32": "int32", "uint32": "uint32",
    "int64": "int64", "uint64": "uint64", "bool": "uint8",
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    vs = variables(np.random.default_rng(5))
    for name, compress in [("plain", False), ("compressed", True)]:
        savemat(os.path.join(a.out, f"{name}.mat"), {**vs, **SKIPPED}, do_compression=compress)
    manifest = {
        "vars": {
            k: {
                "class": CLASSES[str(v.dtype)],
                "logical": v.dtype == np.bool_,
                "dims": list(v.shape),
                "values": [float(x) for x in v.astype(np.float64).flatten(order="C")],
            }
            for k, v in vs.items()
        },
        "skipped": sorted(SKIPPED),
    }
    with open(os.path.join(a.out, "manifest.json"), "w") as f:
        json.dump(manifest, f)


if __name__ == "__main__":
    main()
