"""Convert an official Vis-MVSNet checkpoint to safetensors for tch's VarStore.

    .venv/bin/python scripts/convert_checkpoint.py pretrained_model/vis/20000.tar vis-20000.safetensors

Accepts `{'global_step', 'state_dict'}` or a bare state dict (dict or OrderedDict), in the zip format or the
legacy pickle format of torch 1.4 (what the official `.tar` files are). Strips `module.`, drops
`num_batches_tracked`, checks names and shapes against tests/parity/state_dict_keys.tsv (the official list,
368 keys) and writes float32 tensors atomically (temporary file, then rename). Exit status 1 on any error.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile

import torch
from safetensors.torch import save_file

KEYS_TSV = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "parity", "state_dict_keys.tsv")


class ConversionError(Exception):
    pass


def load_checkpoint(path):
    """torch.load on CPU: weights_only=True first; legacy files it rejects are retried with weights_only=False
    (which can run arbitrary pickled code: only for files you trust), with a warning."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, AttributeError, TypeError) as e:
        print(f"warning: {path}: torch.load(weights_only=True) refused it ({type(e).__name__}); "
              "retrying with weights_only=False, which runs pickled code: use only files you trust",
              file=sys.stderr)
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 (any unpickling failure is a bad input file)
        raise ConversionError(f"{path}: cannot be read by torch.load: {e}") from e


def official_shapes(path=KEYS_TSV):
    """{key without 'module.': shape} for every non-`num_batches_tracked` key of the official list."""
    shapes = {}
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.rstrip("\n").split("\t")
            if len(fields) != 3:
                raise ConversionError(f"{path}:{lineno}: expected 3 tab-separated fields")
            key = fields[0].removeprefix("module.")
            if key.endswith("num_batches_tracked"):
                continue
            dims = fields[1].strip("()").replace(" ", "")
            shapes[key] = tuple(int(x) for x in dims.split(",") if x)
    return shapes


def extract_state_dict(obj, path):
    """The state dict inside a loaded checkpoint, and its global_step (or None)."""
    if isinstance(obj, dict) and "state_dict" in obj:
        state, step = obj["state_dict"], obj.get("global_step")
    else:
        state, step = obj, None
    if not isinstance(state, dict):
        raise ConversionError(f"{path}: expected a state dict or {{'global_step', 'state_dict'}}, "
                              f"got {type(obj).__name__}")
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise ConversionError(f"{path}: state_dict entries that are not (str, tensor): {bad[:10]}")
    return state, step


def convert(state, path, expected):
    """Strip `module.`, drop num_batches_tracked, check against `expected` -> {key: contiguous float32}."""
    out = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        if key.endswith("num_batches_tracked"):
            continue
        if key in out:
            raise ConversionError(f"{path}: key {key} appears twice (with and without 'module.')")
        out[key] = value
    missing = sorted(set(expected) - set(out))
    unexpected = sorted(set(out) - set(expected))
    misshaped = sorted(f"{k}: {tuple(out[k].shape)} != {expected[k]}"
                       for k in set(out) & set(expected) if tuple(out[k].shape) != expected[k])
    nonfloat = sorted(f"{k}: {out[k].dtype}" for k in set(out) & set(expected) if not out[k].is_floating_point())
    problems = []
    for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped),
                         ("not floating point", nonfloat)):
        if items:
            problems.append(f"{len(items)} {title} key(s):\n  " + "\n  ".join(items))
    if problems:
        raise ConversionError(f"{path}: does not match the official key list:\n" + "\n".join(problems))
    return {k: out[k].detach().to(torch.float32).contiguous() for k in expected}


def write_atomic(tensors, path, metadata):
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".convert-", suffix=".safetensors", dir=directory)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=metadata)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", help="official checkpoint (.tar/.pth/.pt, zip or legacy format)")
    ap.add_argument("output", help="output .safetensors")
    args = ap.parse_args(argv)
    try:
        if not os.path.isfile(args.input):
            raise ConversionError(f"{args.input}: no such file")
        state, step = extract_state_dict(load_checkpoint(args.input), args.input)
        tensors = convert(state, args.input, official_shapes())
        metadata = {"source": os.path.basename(args.input)}
        if step is not None:
            metadata["global_step"] = str(step)
        write_atomic(tensors, args.output, metadata)
    except (ConversionError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"global_step: {step if step is not None else 'none'}")
    print(f"wrote {len(tensors)} tensors to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
