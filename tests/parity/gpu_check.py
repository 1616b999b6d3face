"""The Python half of scripts/gpu_check.sh: comparisons, the PyTorch timings and the report.

    python tests/parity/gpu_check.py torch-lib                                # without importing torch
    python tests/parity/gpu_check.py inputs --case eval:4:64,32,16:640x512 ... --dir DIR --machine PART.json
    python tests/parity/gpu_check.py maps DIR_A DIR_B --views 0,1 --stages 3 --out PART.json
    python tests/parity/gpu_check.py bench-ref --device cuda --case eval:4:64,32,16:640x512 ... --out PART.json
    python tests/parity/gpu_check.py torchscript MODEL.pt INPUTS.safetensors EXPECTED.safetensors --device cuda --out PART.json
    python tests/parity/gpu_check.py losses CUDA_LOG.csv CPU_LOG.csv [--fp32-log LOG.csv] --steps 20 --out PART.json
    python tests/parity/gpu_check.py report PARTS_DIR --out gpu_check.json

`torch-lib` prints the folder of torch's libraries. `inputs` writes, per case, the inputs and weights
bench_ref.py and write_bench_inputs.py build (seed 0) for the Rust benchmark into DIR/bench<i>/, and
records this Python's torch and GPU. `maps` compares two vismvs-infer output folders (depth `<view>_flow3.pfm` relative, prob maps
`<view>_flow<k>_prob.pfm` absolute). `bench-ref` times tests/parity/vismvsnet_ref.py (the official
way of computing) on the inputs bench_ref.py builds, on any device, several cases in one process.
`torchscript` runs an exported file with torch.jit.load on a device against the Rust output.
`losses` reads vismvs-train's log.csv files. `report` joins the parts into one JSON whose `passed`
is true when every part passed. Every part is a JSON object with a boolean `passed`.
"""

import argparse
import csv
import json
import math
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Tolerances (docs/gpu.md, "What the check compares").
DEPTH_REL_TOL = 1e-3  # depth, CUDA (float32) against the CPU: max |a - b| / |b|
PROB_ABS_TOL = 1e-3  # prob maps: a window flip moves one pixel by a bin's mass, so a fraction is allowed
PROB_FLIP_FRACTION = 1e-3  # of the pixels may differ by more than PROB_ABS_TOL
TF32_DEPTH_REL_P99 = 1e-2  # TF32 convolutions (10-bit mantissa): sanity bound on the 99th percentile
LOSS_REL_TOL = 1e-3  # first training step's loss, float32 CUDA against the CPU
LOSS_REL_TOL_TF32 = 1e-2
TORCHSCRIPT_ABS_TOL = 1e-3  # exported file in PyTorch against the Rust network, same device and inputs


def write(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def read_pfm(path):
    """A 1-channel PFM as float32 [H, W], top row first."""
    with open(path, "rb") as f:
        data = f.read()
    parts = data.split(b"\n", 3)
    if len(parts) < 4 or parts[0].strip() != b"Pf":
        raise ValueError(f"{path}: not a 1-channel PFM")
    w, h = (int(x) for x in parts[1].split())
    scale = float(parts[2])
    dtype = "<f4" if scale < 0 else ">f4"
    values = np.frombuffer(parts[3][: 4 * w * h], dtype=dtype)
    if values.size != w * h:
        raise ValueError(f"{path}: {values.size} values for {w}x{h}")
    return values.reshape(h, w)[::-1].astype(np.float32)


def stats(diff):
    flat = np.sort(diff.ravel())
    q = lambda p: float(flat[min(len(flat) - 1, int(p * len(flat)))])  # noqa: E731
    return {"max": float(flat[-1]), "p99": q(0.99), "p999": q(0.999), "median": q(0.5), "mean": float(flat.mean())}


def cmd_maps(args):
    views = [int(v) for v in args.views.split(",")]
    depth_rel, prob_abs = [], []
    for v in views:
        a = read_pfm(os.path.join(args.a, f"{v:08d}_flow3.pfm"))
        b = read_pfm(os.path.join(args.b, f"{v:08d}_flow3.pfm"))
        if a.shape != b.shape:
            raise ValueError(f"view {v}: depth {a.shape} against {b.shape}")
        ok = np.isfinite(a) & np.isfinite(b) & (np.abs(b) > 0)
        if not ok.all():
            raise ValueError(f"view {v}: {int((~ok).sum())} non-finite or zero depths")
        depth_rel.append((np.abs(a - b) / np.abs(b)).ravel())
        for k in range(1, args.stages + 1):
            pa = read_pfm(os.path.join(args.a, f"{v:08d}_flow{k}_prob.pfm"))
            pb = read_pfm(os.path.join(args.b, f"{v:08d}_flow{k}_prob.pfm"))
            prob_abs.append(np.abs(pa - pb).ravel())
    d = stats(np.concatenate(depth_rel))
    p_all = np.concatenate(prob_abs)
    p = stats(p_all)
    p["fraction_over_tol"] = float((p_all > PROB_ABS_TOL).mean())
    if args.tf32:
        passed = d["p99"] <= TF32_DEPTH_REL_P99
        rule = f"TF32: depth relative difference p99 <= {TF32_DEPTH_REL_P99:g} (reported, not the float32 bound)"
    else:
        passed = d["max"] <= DEPTH_REL_TOL and p["fraction_over_tol"] <= PROB_FLIP_FRACTION
        rule = (f"depth max relative <= {DEPTH_REL_TOL:g}; prob maps: at most {PROB_FLIP_FRACTION:g} of the "
                f"pixels over {PROB_ABS_TOL:g} absolute")
    out = {"views": views, "depth_rel": d, "prob_abs": p, "rule": rule, "passed": bool(passed)}
    write(args.out, out)
    print(f"maps {args.a} vs {args.b}: depth rel max {d['max']:.3g} (p99 {d['p99']:.3g}), prob abs max "
          f"{p['max']:.3g}, {p['fraction_over_tol']:.2%} over {PROB_ABS_TOL:g}: {'pass' if passed else 'FAIL'}")
    return 0


def parse_case(case):
    """`MODE:NUM_SRC:DEPTH_NUMS:WxH` -> (train?, num_src, stages, width, height)."""
    mode, n, dnums, size = case.split(":")
    if mode not in ("eval", "train"):
        raise ValueError(f"case {case}: mode {mode} is not eval or train")
    w, h = (int(x) for x in size.split("x"))
    stages = [[fs, int(d), s] for fs, d, s in zip((8, 4, 2), dnums.split(","), (4, 2, 1))]
    return mode == "train", int(n), stages, w, h


def bench_setup(case):
    """The model (random weights) and inputs bench_ref.py builds for a case, seed 0, on the CPU."""
    import torch
    from make_fixtures import make_cams, make_gt, randomise_weights, smooth_noise
    from vismvsnet_ref import Fusion, VisMVSNet

    _, num_src, stages, w, h = parse_case(case)
    gen = torch.Generator().manual_seed(0)
    model = VisMVSNet(stages, Fusion.VISIBILITY)
    randomise_weights(model, gen)
    cams = make_cams(gen, stages, h, w, num_src)
    images = smooth_noise(gen, (1, num_src + 1, 3, h, w), (4, 8, 16))
    gt = make_gt(gen, cams, h, w)
    return model, cams, images, gt


def cmd_torch_lib(args):
    import importlib.util

    spec = importlib.util.find_spec("torch")
    if spec is None or spec.origin is None:
        raise ValueError(f"{sys.executable} has no torch")
    print(os.path.join(os.path.dirname(spec.origin), "lib"))
    return 0


def cmd_inputs(args):
    import torch
    from safetensors.torch import save_file
    from make_fixtures import weights_dict

    cuda = torch.cuda.is_available()
    write(args.machine, {"torch": torch.__version__, "cuda_available": cuda,
                         "gpu": torch.cuda.get_device_name(0) if cuda else None,
                         "cudnn": torch.backends.cudnn.version() if cuda else None, "passed": True})
    for i, case in enumerate(args.case):
        model, cams, images, gt = bench_setup(case)
        out = os.path.join(args.dir, f"bench{i}")
        os.makedirs(out, exist_ok=True)
        save_file({"images": images.contiguous(), "cams": cams.contiguous(), "gt": gt.contiguous()},
                  os.path.join(out, "inputs.safetensors"))
        save_file(weights_dict(model), os.path.join(out, "weights.safetensors"))
    return 0


def sync(device):
    """Waits for the device's queued kernels (CUDA runs them asynchronously)."""
    if device.type == "cuda":
        import torch

        torch.cuda.synchronize(device)


def cmd_bench_ref(args):
    import torch
    from vismvsnet_ref import PAPER_STAGE_WEIGHTS, Fusion, vis_mvsnet_loss

    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    results = []
    for case in args.case:
        train, num_src, stages, w, h = parse_case(case)
        model, cams, images, gt = bench_setup(case)
        model, cams, images, gt = model.to(device), cams.to(device), images.to(device), gt.to(device)
        max_d = stages[0][1] * stages[0][2]

        def step():
            if train:
                model.train()
                model.zero_grad(set_to_none=True)
                out = model(images, cams)
                loss, _ = vis_mvsnet_loss(out, gt, cams, max_d, PAPER_STAGE_WEIGHTS, Fusion.VISIBILITY)
                loss.backward()
            else:
                model.eval()
                with torch.no_grad():
                    model(images, cams)

        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        step()  # warm-up
        sync(device)
        runs = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            step()
            sync(device)
            runs.append(time.perf_counter() - t)
        row = {"case": case, "mode": "train" if train else "eval", "num_src": num_src, "width": w, "height": h, "stages": stages,
               "median_s": round(statistics.median(runs), 4), "runs_s": [round(r, 4) for r in runs]}
        if device.type == "cuda":
            row["peak_cuda_gib"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 3)
        results.append(row)
        print(f"reference {case} on {device}: median {row['median_s']:.4f} s", flush=True)
        del model, images, cams, gt
        if device.type == "cuda":
            torch.cuda.empty_cache()
    write(args.out, {"device": str(device), "torch": torch.__version__, "threads": args.threads,
                     "repeats": args.repeats, "cases": results, "passed": True})
    return 0


def cmd_torchscript(args):
    import torch
    from safetensors.torch import load_file

    device = torch.device(args.device)
    model = torch.jit.load(args.model, map_location=device)
    model.eval()
    inputs = load_file(args.inputs)
    want = load_file(args.expected)["output"].float()
    with torch.no_grad():
        got = model(inputs["images"].to(device), inputs["cams"].to(device))
    sync(device)
    got = got.float().cpu()
    if got.shape != want.shape:
        raise ValueError(f"output {tuple(got.shape)} against the Rust network's {tuple(want.shape)}")
    diff = (got - want).abs()
    depth_rel = (diff[:, 0] / want[:, 0].abs().clamp_min(1e-12)).max().item()
    per_channel = diff.flatten(2).amax(2)[0].tolist()
    prob_over = (diff[:, 1:] > TORCHSCRIPT_ABS_TOL).float().mean().item()
    passed = math.isfinite(depth_rel) and depth_rel <= DEPTH_REL_TOL and prob_over <= PROB_FLIP_FRACTION
    out = {"device": str(device), "torch": torch.__version__, "depth_rel_max": depth_rel,
           "max_abs_per_channel": per_channel, "prob_fraction_over_tol": prob_over,
           "rule": f"depth max relative <= {DEPTH_REL_TOL:g}; prob maps: at most {PROB_FLIP_FRACTION:g} of the "
                   f"pixels over {TORCHSCRIPT_ABS_TOL:g} absolute",
           "passed": bool(passed)}
    write(args.out, out)
    print(f"torchscript on {device}: depth rel max {depth_rel:.3g}, per channel max abs "
          f"{', '.join(f'{x:.3g}' for x in per_channel)}: {'pass' if passed else 'FAIL'}")
    return 0


def train_rows(path):
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r["phase"] == "train"]


def cmd_losses(args):
    cuda, cpu = train_rows(args.cuda_log), train_rows(args.cpu_log)
    if not cuda or not cpu:
        raise ValueError("a training log without train rows")
    first_cuda, first_cpu = float(cuda[0]["loss"]), float(cpu[0]["loss"])
    losses = [float(r["loss"]) for r in cuda]
    rel = abs(first_cuda - first_cpu) / abs(first_cpu)
    out = {"steps": len(cuda), "losses": losses, "first_loss": first_cuda, "first_loss_cpu": first_cpu,
           "first_loss_rel_diff": rel, "step_seconds": [float(r["seconds"]) for r in cuda]}
    ok = len(cuda) == args.steps and all(math.isfinite(x) for x in losses)
    if args.fp32_log:
        first_fp32 = float(train_rows(args.fp32_log)[0]["loss"])
        out["first_loss_fp32"] = first_fp32
        out["first_loss_fp32_rel_diff"] = abs(first_fp32 - first_cpu) / abs(first_cpu)
        ok = ok and out["first_loss_fp32_rel_diff"] <= LOSS_REL_TOL and rel <= LOSS_REL_TOL_TF32
        out["rule"] = (f"{args.steps} finite steps; first loss float32 (TF32 off) within {LOSS_REL_TOL:g} "
                       f"relative of the CPU's, with TF32 within {LOSS_REL_TOL_TF32:g}")
    else:
        ok = ok and rel <= LOSS_REL_TOL
        out["rule"] = f"{args.steps} finite steps; first loss within {LOSS_REL_TOL:g} relative of the CPU's"
    out["passed"] = bool(ok)
    write(args.out, out)
    print(f"training: {len(cuda)} steps, first loss {first_cuda:.6g} against the CPU's {first_cpu:.6g} "
          f"(rel {rel:.3g}), last {losses[-1]:.6g}: {'pass' if ok else 'FAIL'}")
    return 0


def cmd_report(args):
    parts = {}
    for name in sorted(os.listdir(args.parts)):
        if name.endswith(".json"):
            with open(os.path.join(args.parts, name)) as f:
                parts[name[: -len(".json")]] = json.load(f)
    missing = [p for p in args.expect.split(",") if p and p not in parts]
    report = dict(parts)
    report["missing_parts"] = missing
    # Rust against PyTorch, per timed case: the Rust median over the reference's.
    rust = []
    rust_path = os.path.join(args.parts, "bench_rust.jsonl")
    if os.path.exists(rust_path):
        with open(rust_path) as f:
            rust = [json.loads(line) for line in f if line.strip()]
        report["bench_rust"] = {"cases": rust}
    ref = parts.get("bench_ref", {}).get("cases", [])
    if [r["case"] for r in rust] != [t["case"] for t in ref]:
        missing.append("bench_rust (the same cases as bench_ref)")
    report["ratios"] = [
        {"case": r["case"], "rust_s": r["bench"]["median_s"], "torch_s": t["median_s"],
         "rust_over_torch": round(r["bench"]["median_s"] / t["median_s"], 3) if t["median_s"] else None}
        for r, t in zip(rust, ref)
    ]
    report["failed_parts"] = sorted(k for k, v in parts.items() if isinstance(v, dict) and not v.get("passed"))
    for k, v in json.loads(args.meta or "{}").items():
        report[k] = v
    report["passed"] = not missing and not report["failed_parts"] and not report.get("failed_steps")
    write(args.out, report)
    for r in report["ratios"]:
        print(f"time {r['case']}: Rust {r['rust_s']:.4f} s, PyTorch {r['torch_s']:.4f} s, ratio {r['rust_over_torch']}")
    print(f"gpu check: {'passed' if report['passed'] else 'FAILED'}"
          + (f" (missing {', '.join(missing)})" if missing else "")
          + (f" (failed {', '.join(report['failed_parts'])})" if report["failed_parts"] else "")
          + (f" (failed steps {', '.join(report['failed_steps'])})" if report.get("failed_steps") else ""))
    return 0 if report["passed"] else 1


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("torch-lib")
    i = sub.add_parser("inputs")
    i.add_argument("--case", action="append", required=True, help="MODE:NUM_SRC:DEPTH_NUMS:WxH")
    i.add_argument("--dir", required=True)
    i.add_argument("--machine", required=True, help="where to record torch and the GPU (a part)")
    m = sub.add_parser("maps")
    m.add_argument("a")
    m.add_argument("b")
    m.add_argument("--views", required=True)
    m.add_argument("--stages", type=int, default=3)
    m.add_argument("--tf32", action="store_true", help="A ran with TF32 convolutions: the looser bound")
    m.add_argument("--out", required=True)
    b = sub.add_parser("bench-ref")
    b.add_argument("--device", default="cpu")
    b.add_argument("--case", action="append", required=True, help="MODE:NUM_SRC:DEPTH_NUMS:WxH")
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--out", required=True)
    t = sub.add_parser("torchscript")
    t.add_argument("model")
    t.add_argument("inputs")
    t.add_argument("expected")
    t.add_argument("--device", default="cpu")
    t.add_argument("--out", required=True)
    lo = sub.add_parser("losses")
    lo.add_argument("cuda_log")
    lo.add_argument("cpu_log")
    lo.add_argument("--fp32-log")
    lo.add_argument("--steps", type=int, required=True)
    lo.add_argument("--out", required=True)
    r = sub.add_parser("report")
    r.add_argument("parts")
    r.add_argument("--expect", default="", help="comma list of part names that must be there")
    r.add_argument("--meta", help="JSON object merged into the report")
    r.add_argument("--out", required=True)
    args = ap.parse_args()
    fn = {"torch-lib": cmd_torch_lib, "inputs": cmd_inputs, "maps": cmd_maps, "bench-ref": cmd_bench_ref, "torchscript": cmd_torchscript, "losses": cmd_losses,
          "report": cmd_report}[args.cmd]
    try:
        return fn(args)
    except (OSError, ValueError, KeyError, RuntimeError) as e:
        print(f"error: {args.cmd}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
