"""Write the PyTorch parity fixtures (one sub-folder per case; the protocol is in tests/parity.rs).

    .venv/bin/python tests/parity/make_fixtures.py --out DIR [--case eval_visibility ...]

Deterministic: every case seeds its own generator (weights, cameras, images, GT), so a case's files do not
depend on which other cases are written. `official_checkpoint` uses the same seed as `eval_visibility`, so its
converted checkpoint equals eval_visibility's weights.safetensors and its expected outputs are the same.
weights.safetensors holds the keys of the configured stages only (a single-stage case has no stage2/stage3).
Train cases also get expected64.safetensors: loss.* and grad.* of the same step run in float64 (weights and
inputs cast up), since float32 gradients are ill-conditioned at the 1e-3 level here.
Beyond the protocol, each case also gets prob_margin.safetensors (`stage{k}.prob_margin`, see prob_margins()):
pixels where the prob map's hard window is within a float error of flipping a bin.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vismvsnet_ref import (  # noqa: E402
    FEATURE_SCALES, PAPER_STAGE_WEIGHTS, PROB_WINDOW, Fusion, VisMVSNet, vis_mvsnet_loss,
)

H, W, V = 64, 80, 2
THREE_STAGES = [[8, 16, 4], [4, 8, 2], [2, 8, 1]]
SINGLE_STAGE = [[4, 32, 1]]
SCENE_NEAR, SCENE_FAR = 2.0, 4.5  # hypotheses of stage 1 cover [d_min, d_min + D1*s1*interval)

# name -> (fusion, stages, train, seed)
CASES = OrderedDict(
    eval_visibility=("visibility", THREE_STAGES, False, 1),
    eval_average=("average", THREE_STAGES, False, 2),
    eval_maxpool=("maxpool", THREE_STAGES, False, 3),
    eval_variance=("variance", THREE_STAGES, False, 4),
    eval_single_stage=("visibility", SINGLE_STAGE, False, 15),  # seed 5 put a pixel 6e-6 from a prob-window edge
    train_visibility=("visibility", THREE_STAGES, True, 6),
    train_average=("average", THREE_STAGES, True, 7),
    train_variance=("variance", THREE_STAGES, True, 8),
    train_single_stage=("visibility", SINGLE_STAGE, True, 9),
    official_checkpoint=("visibility", THREE_STAGES, False, 1),
)


# ----------------------------------------------------------------------------------------------------------
# Random but consistent inputs


def look_at(centre, target, gen):
    """World->camera [4, 4] for a camera at `centre` looking at `target` (x right, y down, z forward), with a
    small random roll."""
    z = target - centre
    z = z / z.norm()
    down = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64) + 0.05 * torch.randn(3, generator=gen, dtype=torch.float64)
    x = torch.linalg.cross(down, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows = camera axes in world coordinates
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3] = R
    E[:3, 3] = -R @ centre
    return E


def make_cams(gen, stages, h=H, w=W, num_src=V):
    """[1, num_src+1, 2, 4, 4]: ref at the origin looking down +z, sources 0.1-0.3 away looking at the same point."""
    d1, s1 = stages[0][1], stages[0][2]
    interval = (SCENE_FAR - SCENE_NEAR) / (d1 * s1)
    K = torch.eye(4, dtype=torch.float64)
    f = w * (0.95 + 0.1 * torch.rand((), generator=gen, dtype=torch.float64))
    K[0, 0], K[1, 1] = f, f * (0.98 + 0.04 * torch.rand((), generator=gen, dtype=torch.float64))
    K[0, 2] = w / 2 + torch.randn((), generator=gen, dtype=torch.float64)
    K[1, 2] = h / 2 + torch.randn((), generator=gen, dtype=torch.float64)
    K[3] = torch.tensor([SCENE_NEAR, interval, d1 * s1, SCENE_NEAR + (d1 * s1 - 1) * interval])
    target = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    cams = []
    for v in range(num_src + 1):
        if v == 0:
            E = torch.eye(4, dtype=torch.float64)
        else:
            direction = torch.randn(3, generator=gen, dtype=torch.float64)
            direction[2] *= 0.2  # mostly sideways baselines
            dist = 0.1 + 0.2 * torch.rand((), generator=gen, dtype=torch.float64)
            E = look_at(direction / direction.norm() * dist, target, gen)
        cams.append(torch.stack([E, K]))
    return torch.stack(cams).unsqueeze(0).float().contiguous()


def smooth_noise(gen, shape, cells):
    """Sum of bicubically upsampled noise octaves, `shape` [..., h, w], normalised to zero mean and unit std."""
    out = torch.zeros(shape)
    for octave, amp in zip(cells, (1.0, 0.6, 0.35)):
        coarse = torch.randn(*shape[:-2], octave, octave * shape[-1] // shape[-2], generator=gen)
        flat = coarse.reshape(-1, 1, *coarse.shape[-2:])
        out = out + amp * F.interpolate(flat, size=shape[-2:], mode="bicubic", align_corners=False).reshape(shape)
    out = out + 0.1 * torch.randn(shape, generator=gen)
    return (out - out.mean()) / out.std()


def make_gt(gen, cams, h=H, w=W):
    """[1, 1, h, w]: a smooth surface inside the range, a patch beyond it and some zero (invalid) pixels."""
    d0, interval, dnum = cams[0, 0, 1, 3, :3].tolist()
    mid = d0 + 0.5 * dnum * interval
    depth = mid + 0.25 * dnum * interval * smooth_noise(gen, (1, 1, h, w), (2, 3, 5)).clamp(-1.8, 1.8)
    depth[..., : h // 8, : w // 8] = d0 + (dnum + 10) * interval  # beyond the strict range
    depth[torch.rand(1, 1, h, w, generator=gen) < 0.1] = 0.0
    return depth.contiguous()


# ----------------------------------------------------------------------------------------------------------
# Random weights


def randomise_weights(model, gen):
    """Xavier-uniform convs; BN affine and running stats randomised (var positive)."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
                if not m.weight.requires_grad:  # the frozen Sobel kernel stays
                    continue
                fan_in, fan_out = nn.init._calculate_fan_in_and_fan_out(m.weight)  # as xavier_uniform_
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                m.weight.copy_((torch.rand(m.weight.shape, generator=gen) * 2 - 1) * bound)
            elif isinstance(m, nn.modules.batchnorm._BatchNorm):
                c = m.num_features
                m.weight.copy_(0.8 + 0.4 * torch.rand(c, generator=gen))
                m.bias.copy_(0.1 * torch.randn(c, generator=gen))
                m.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
                m.running_var.copy_(0.5 + torch.rand(c, generator=gen))
                m.num_batches_tracked.fill_(1000)


def calibrate_running_stats(model, images, cams, gen):
    """Set every BN's running stats to its batch stats on these inputs (x a random factor), so that eval-mode
    activations stay O(1) through the deep networks instead of drifting with arbitrary statistics."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.momentum = None  # cumulative average over this single call (pair volumes: all sources)
        m.reset_running_stats()
    model.train()
    with torch.no_grad():
        model(images, cams)
    with torch.no_grad():
        for m in bns:
            m.momentum = 0.1
            c = m.num_features
            m.running_mean.add_(0.05 * torch.randn(c, generator=gen) * m.running_var.sqrt())
            m.running_var.mul_(0.8 + 0.4 * torch.rand(c, generator=gen))
            m.num_batches_tracked.fill_(1000)


def weights_dict(model):
    """Official keys (no `module.`, no num_batches_tracked) -> contiguous float32 clones."""
    return OrderedDict(
        (k, v.detach().clone().float().contiguous())
        for k, v in model.state_dict().items()
        if not k.endswith("num_batches_tracked")
    )


def grad_param_names(fusion, stages):
    names = ["feat_ext.init_conv.0.weight"]
    names += [f"feat_ext.final_conv_{FEATURE_SCALES.index(s[0]) + 1}.weight" for s in stages]
    for k in range(1, len(stages) + 1):
        if fusion != Fusion.VARIANCE:
            names += [f"stage{k}.reg.unet.enc_blocks.reg14_0.0.conv1.weight", f"stage{k}.reg_pair.final_conv.weight"]
        if fusion == Fusion.VISIBILITY:  # S reaches the loss only through the visibility weights / uncert term
            names.append(f"stage{k}.uncert_net.head_convs.0.weight")
        names += [f"stage{k}.reg_fuse.unet.enc_blocks.reg24_0.0.conv1.weight", f"stage{k}.reg_fuse.final_conv.weight"]
    return names


# ----------------------------------------------------------------------------------------------------------
# Cases


def expected_outputs(out):
    exp = OrderedDict()
    for i, f in enumerate(out.features, start=1):
        exp[f"feat.{i}"] = f
    for k, st in enumerate(out.stages, start=1):
        exp[f"stage{k}.depth"] = st.depth
        exp[f"stage{k}.prob"] = st.prob
        for i, p in enumerate(st.pairs):
            exp[f"stage{k}.pair{i}.depth"] = p.depth
            exp[f"stage{k}.pair{i}.log_uncertainty"] = p.log_uncertainty
    exp["final.depth"] = out.final_depth
    for k, p in enumerate(out.final_probs, start=1):
        exp[f"final.prob{k}"] = p
    return exp


def prob_margins(out, stages):
    """stage{k}.prob_margin [1, 1, h, w]: min over bins k of | |k - E| - 2 |. The prob map's window is a hard
    comparison, so where this is below an implementation's error in E, one bin can flip in or out of the sum."""
    margins = OrderedDict()
    for k, (st, (_, depth_num, _)) in enumerate(zip(out.stages, stages), start=1):
        e = st.expected_index.detach()
        idx = torch.arange(depth_num, dtype=e.dtype).view(1, -1, 1, 1)
        margins[f"stage{k}.prob_margin"] = ((idx - e).abs() - PROB_WINDOW).abs().amin(1, keepdim=True)
    return margins


def tensors(d):
    return OrderedDict((k, v.detach().float().contiguous().clone()) for k, v in d.items())


def train_step(model, images, cams, gt, max_d, stage_weights, fusion, grad_params):
    """model.train() forward + loss -> (ModelOutput, {'loss.total', 'loss.stage{k}.*', 'grad.<name>'})."""
    model.train()
    out = model(images, cams)
    total, terms = vis_mvsnet_loss(out, gt, cams, max_d, stage_weights, fusion)
    params = dict(model.named_parameters())
    grads = torch.autograd.grad(total, [params[n] for n in grad_params])
    result = OrderedDict([("loss.total", total)])
    result.update((f"loss.{key}", value) for key, value in terms.items())
    result.update((f"grad.{n}", g) for n, g in zip(grad_params, grads))
    return out, result


def check_same_valid_pixels(out, gt, cams, max_d):
    """The loss's valid masks must not depend on float32 vs float64 (no GT pixel within rounding of an end)."""
    for st in out.stages:
        masks = []
        for dtype in (torch.float32, torch.float64):
            g, c = gt.to(dtype), cams.to(dtype)
            gt_k = F.interpolate(g, size=st.depth.shape[-2:], mode="bilinear", align_corners=False)
            d0, interval = c[0, 0, 1, 3, 0], c[0, 0, 1, 3, 1]
            masks.append((gt_k >= d0) & (gt_k <= d0 + (max_d - 2) * interval))
        assert torch.equal(*masks), "valid pixels differ between float32 and float64"


def make_case(name, out_dir):
    fusion_name, stages, train, seed = CASES[name]
    fusion = Fusion(fusion_name)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = VisMVSNet(stages, fusion)
    randomise_weights(model, gen)
    cams = make_cams(gen, stages)
    images = smooth_noise(gen, (1, V + 1, 3, H, W), (4, 8, 16)).contiguous()
    calibrate_running_stats(model, images, cams, gen)
    stage_weights = PAPER_STAGE_WEIGHTS if len(stages) == 3 else [1.0]
    max_d = int(stages[0][1] * stages[0][2])
    weights = weights_dict(model)  # before the training forward updates the running stats

    case_dir = os.path.join(out_dir, name)
    os.makedirs(case_dir, exist_ok=True)
    inputs = OrderedDict(images=images, cams=cams)
    grad_params = []
    expected64 = None
    if train:
        gt = make_gt(gen, cams)
        inputs["gt"] = gt
        grad_params = grad_param_names(fusion, stages)
        out, loss_and_grads = train_step(model, images, cams, gt, max_d, stage_weights, fusion, grad_params)
        expected = expected_outputs(out)
        expected.update(loss_and_grads)
        # The same step in float64 (weights and inputs cast up): the float32 stage-3 grads scatter by up to ~1% of
        # max|g| between implementations (train-mode BN on tiny batches), float64 ones agree to ~1e-9.
        model64 = VisMVSNet(stages, fusion)
        missing, unexpected = model64.load_state_dict(weights, strict=False)
        assert not unexpected and all(k.endswith("num_batches_tracked") for k in missing), (missing, unexpected)
        model64.double()
        _, expected64 = train_step(model64, images.double(), cams.double(), gt.double(), max_d, stage_weights,
                                   fusion, grad_params)
        check_same_valid_pixels(out, gt, cams, max_d)
    else:
        model.eval()
        with torch.no_grad():
            out = model(images, cams)
        expected = expected_outputs(out)
    for key, value in expected.items():
        assert torch.isfinite(value).all(), f"{name}: {key} is not finite"

    config = dict(fusion=fusion_name, stages=stages, train=train, num_src=V, height=H, width=W, max_d=max_d,
                  stage_weights=stage_weights, grad_params=grad_params, seed=seed)
    with open(os.path.join(case_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=1)
    save_file(tensors(inputs), os.path.join(case_dir, "inputs.safetensors"))
    save_file(tensors(expected), os.path.join(case_dir, "expected.safetensors"))
    if expected64 is not None:
        assert all(torch.isfinite(v).all() for v in expected64.values()), f"{name}: float64 run not finite"
        save_file(OrderedDict((k, v.detach().contiguous().clone()) for k, v in expected64.items()),
                  os.path.join(case_dir, "expected64.safetensors"))
    save_file(tensors(prob_margins(out, stages)), os.path.join(case_dir, "prob_margin.safetensors"))
    if name == "official_checkpoint":
        full = model.state_dict()  # after eval: running stats are those of `weights`
        state = OrderedDict(("module." + k, v.detach().clone()) for k, v in full.items())
        torch.save({"global_step": 123, "state_dict": state}, os.path.join(case_dir, "official.tar"),
                   _use_new_zipfile_serialization=False)
    else:
        save_file(weights, os.path.join(case_dir, "weights.safetensors"))
    return out, expected


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder (one sub-folder per case)")
    ap.add_argument("--case", nargs="*", choices=list(CASES), help="cases to write (default: all)")
    # 1 thread by default: on the shared 2-core machine under load, 2 OpenMP threads spin and made the whole
    # run 192 s instead of 13 s (measured). Results differ between thread counts only at float rounding (~1e-6).
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    for name in args.case or list(CASES):
        t = time.time()
        make_case(name, args.out)
        print(f"{name}: {time.time() - t:.2f} s")
    print(f"all: {time.time() - t0:.2f} s")


if __name__ == "__main__":
    main()
