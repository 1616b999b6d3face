"""Time the PyTorch reference (which computes the official way: src features repeated D times, per-pixel
homographies, one pair volume at a time), as a baseline for the Rust implementation.

    .venv/bin/python tests/parity/bench_ref.py --height 512 --width 640 --num-src 4 --depth-nums 64,32,16
    .venv/bin/python tests/parity/bench_ref.py --train --num-src 3          # 32,16,8 by default

Eval: model.eval() + no_grad forward. --train: model.train() forward + loss + backward (no optimiser step).
One warm-up run, then --repeats timed runs. Prints one JSON line: median_s, runs_s, peak_rss_gib (of this
process, including the warm-up) and the settings. Memory-allocator settings (GLIBC_TUNABLES) are taken from the
environment and reported, not set.
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_fixtures import make_cams, make_gt, randomise_weights, smooth_noise  # noqa: E402
from vismvsnet_ref import PAPER_STAGE_WEIGHTS, Fusion, VisMVSNet, vis_mvsnet_loss  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--num-src", type=int, default=None, help="source views (default 2 eval, 3 train)")
    ap.add_argument("--depth-nums", default=None, help="comma list (default 64,32,16 eval, 32,16,8 train)")
    ap.add_argument("--interval-scales", default="4,2,1")
    ap.add_argument("--fusion", default="visibility", choices=[f.value for f in Fusion])
    ap.add_argument("--train", action="store_true", help="time forward + loss + backward in training mode")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.height % 16 or args.width % 16:
        ap.error("height and width must be multiples of 16")
    torch.set_num_threads(args.threads)
    num_src = args.num_src or (3 if args.train else 2)
    depth_nums = [int(x) for x in (args.depth_nums or ("32,16,8" if args.train else "64,32,16")).split(",")]
    scales = [int(x) for x in args.interval_scales.split(",")]
    if len(depth_nums) != len(scales) or len(depth_nums) > 3:
        ap.error("--depth-nums and --interval-scales need the same length (at most 3)")
    stages = [[fs, d, s] for fs, d, s in zip((8, 4, 2)[3 - len(depth_nums):], depth_nums, scales)]
    fusion = Fusion(args.fusion)

    gen = torch.Generator().manual_seed(0)
    model = VisMVSNet(stages, fusion)
    randomise_weights(model, gen)
    h, w = args.height, args.width
    cams = make_cams(gen, stages, h, w, num_src)
    images = smooth_noise(gen, (1, num_src + 1, 3, h, w), (4, 8, 16))
    gt = make_gt(gen, cams, h, w)
    max_d = stages[0][1] * stages[0][2]
    weights = PAPER_STAGE_WEIGHTS[3 - len(stages):]

    def step():
        if args.train:
            model.train()
            model.zero_grad(set_to_none=True)
            out = model(images, cams)
            loss, _ = vis_mvsnet_loss(out, gt, cams, max_d, weights, fusion)
            loss.backward()
        else:
            model.eval()
            with torch.no_grad():
                model(images, cams)

    step()  # warm-up
    runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        step()
        runs.append(time.perf_counter() - t)
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    print(json.dumps(dict(
        median_s=round(statistics.median(runs), 3), runs_s=[round(r, 3) for r in runs],
        peak_rss_gib=round(peak_gib, 3), mode="train" if args.train else "eval", height=h, width=w,
        num_src=num_src, stages=stages, fusion=args.fusion, threads=args.threads, torch=torch.__version__,
        glibc_tunables=os.environ.get("GLIBC_TUNABLES", ""))))


if __name__ == "__main__":
    main()
