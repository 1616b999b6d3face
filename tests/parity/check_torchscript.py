"""Run an exported TorchScript model on a fixture's inputs and compare with the expected output.

    .venv/bin/python tests/parity/check_torchscript.py MODEL.pt INPUTS.safetensors EXPECTED.safetensors [--tol 1e-4]

The model is called as `model(images, cams)` (images [1, V+1, 3, H, W], cams [1, V+1, 2, 4, 4]) and must return
one tensor [1, 1 + n_stages, H/2, W/2]: final depth, then the stage prob maps (the export's documented layout).
It is compared with EXPECTED's `output`; a make_fixtures.py expected file (no `output`) is accepted too: the
tensor is then assembled from `final.depth` and `final.prob1..n`. Prints the max abs diff; exit 1 on mismatch.
"""

import argparse
import sys

import torch
from safetensors.torch import load_file


def expected_output(expected, path):
    if "output" in expected:
        return expected["output"]
    probs = sorted((k for k in expected if k.startswith("final.prob")), key=lambda k: int(k[len("final.prob"):]))
    if "final.depth" not in expected or not probs:
        raise KeyError(f"{path}: neither `output` nor `final.depth` + `final.prob<k>`")
    return torch.cat([expected["final.depth"]] + [expected[k] for k in probs], dim=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("inputs")
    ap.add_argument("expected")
    ap.add_argument("--tol", type=float, default=1e-4, help="max abs diff allowed (default 1e-4)")
    args = ap.parse_args()
    try:
        model = torch.jit.load(args.model, map_location="cpu")
        model.eval()
        inputs = load_file(args.inputs)
        want = expected_output(load_file(args.expected), args.expected)
        with torch.no_grad():
            got = model(inputs["images"], inputs["cams"])
    except (RuntimeError, KeyError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not isinstance(got, torch.Tensor):
        print(f"error: {args.model} returned {type(got).__name__}, expected one tensor", file=sys.stderr)
        return 1
    if got.shape != want.shape:
        print(f"error: output shape {tuple(got.shape)} != expected {tuple(want.shape)}", file=sys.stderr)
        return 1
    diff = (got.float() - want.float()).abs()
    max_diff = diff.max().item() if diff.numel() else 0.0
    per_channel = [f"{d:.3g}" for d in diff.flatten(2).amax(2)[0].tolist()]
    print(f"max abs diff {max_diff:.3g} (per channel {', '.join(per_channel)}), tolerance {args.tol:g}")
    if not max_diff <= args.tol:  # also catches NaN
        print("MISMATCH", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
