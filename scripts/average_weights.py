#!/usr/bin/env python3
"""Averages the weights of several checkpoints of one run (Polyak / stochastic weight averaging of
the last checkpoints at a low learning rate): every floating-point tensor is the mean of the inputs'
tensors (computed in float64, stored in the inputs' dtype); other tensors come from the last input.
The inputs must hold the same names and shapes. The output is written atomically.

  .venv/bin/python scripts/average_weights.py A.safetensors B.safetensors [...] --out AVG.safetensors
"""
import argparse
import os
import sys
import tempfile

import numpy as np
from safetensors.numpy import load_file, save_file


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("inputs", nargs="+")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    if len(a.inputs) < 2:
        sys.exit("error: give at least two checkpoints to average")
    tensors = []
    for path in a.inputs:
        try:
            tensors.append(load_file(path))
        except Exception as e:  # the file name in the message, then exit non-zero
            sys.exit(f"error: {path}: {e}")
    names = set(tensors[0])
    for path, t in zip(a.inputs[1:], tensors[1:]):
        if set(t) != names:
            sys.exit(f"error: {path}: its tensor names differ from {a.inputs[0]}'s")
        for k in names:
            if t[k].shape != tensors[0][k].shape:
                sys.exit(f"error: {path}: {k} is {t[k].shape}, {a.inputs[0]} has {tensors[0][k].shape}")
    out = {}
    for k in sorted(names):
        last = tensors[-1][k]
        if np.issubdtype(last.dtype, np.floating):
            out[k] = np.mean([t[k].astype(np.float64) for t in tensors], axis=0).astype(last.dtype)
        else:
            out[k] = last
    folder = os.path.dirname(os.path.abspath(a.out))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".avg", suffix=".safetensors")
    os.close(fd)
    try:
        save_file(out, tmp)
        os.replace(tmp, a.out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    print(f"{a.out}: mean of {len(a.inputs)} checkpoints, {len(out)} tensors")


if __name__ == "__main__":
    main()
