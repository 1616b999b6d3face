"""A compact PyTorch reference of Vis-MVSNet (Zhang et al., BMVC 2020), written from a description of
what the official implementation computes (its model_cas.py, nn_utils.py and homography.py: network,
geometry and loss, with the official code's quirks kept), not copied from the official code.

It is the oracle of the Rust parity tests (tests/parity.rs, via make_fixtures.py), so it does things the
official way even where that is slow: the source feature is repeated D times and warped with one homography per
(depth, pixel), the homography is composed per (depth, pixel) under no_grad, pair volumes go through `reg`
one source at a time (so in training mode each pair volume has its own BN batch statistics).

Module names give exactly the official state_dict keys (without `module.`): `check_state_dict_keys()`.

Tensor conventions: images [B, V+1, 3, H, W] (ref first), cams [B, V+1, 2, 4, 4] in the official layout
(cam[0] = world->camera extrinsic, cam[1][:3,:3] = K at the input resolution, cam[1][3] = (d_min, interval,
d_num, d_max)). Stages are `[[feature_scale, depth_num, interval_scale], ...]`, e.g. the paper's
`[[8, 64, 4], [4, 32, 2], [2, 16, 1]]`; a stage with feature_scale 8/4/2 uses FeatExt output 1/2/3.
"""

from __future__ import annotations

import csv
import enum
import os
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

KEYS_TSV = os.path.join(os.path.dirname(os.path.abspath(__file__)), "state_dict_keys.tsv")

PAPER_STAGES = [[8, 32, 4], [4, 16, 2], [2, 8, 1]]  # training; test uses 64/32/16
PAPER_STAGE_WEIGHTS = [0.5, 1.0, 2.0]
FEATURE_SCALES = (8, 4, 2)  # FeatExt output k (0-based) has 1/FEATURE_SCALES[k] of the input resolution
GROUPS = 8  # group-wise correlation: 32 channels = 8 groups x 4
PROB_WINDOW = 2  # prob map: sum of p over bins with |k - E[k]| <= 2


class Fusion(enum.Enum):
    """How the pair latent volumes are fused (in the official `model_cas.py`); `variance` is the paper's MVSNet-style baseline."""

    VISIBILITY = "visibility"  # official mode 'soft': weights exp(-S_i)
    AVERAGE = "average"
    MAXPOOL = "maxpool"
    VARIANCE = "variance"


# ----------------------------------------------------------------------------------------------------------
# Building blocks (`BasicBlock`, `_make_layer` and `UNet` of the official `nn_utils.py`)


def _conv(dim, *args, **kw):
    return (nn.Conv2d if dim == 2 else nn.Conv3d)(*args, bias=False, **kw)


def _bn(dim, c):
    return (nn.BatchNorm2d if dim == 2 else nn.BatchNorm3d)(c)


class BasicBlock(nn.Module):
    """conv3x3 -> BN -> ReLU -> conv3x3 -> BN -> + residual -> ReLU (2D or 3D)."""

    def __init__(self, inplanes, planes, stride=1, downsample=None, dim=2):
        super().__init__()
        self.conv1 = _conv(dim, inplanes, planes, 3, stride=stride, padding=1)
        self.bn1 = _bn(dim, planes)
        self.conv2 = _conv(dim, planes, planes, 3, stride=1, padding=1)
        self.bn2 = _bn(dim, planes)
        self.downsample = downsample

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        residual = x if self.downsample is None else self.downsample(x)
        return F.relu(out + residual)


def make_layer(inplanes, planes, blocks, stride, dim):
    """Sequential of `blocks` BasicBlocks; the first gets the stride and (if needed) a 1x1 conv + BN downsample."""
    downsample = None
    if stride != 1 or inplanes != planes:
        downsample = nn.Sequential(_conv(dim, inplanes, planes, 1, stride=stride), _bn(dim, planes))
    layers = [BasicBlock(inplanes, planes, stride, downsample, dim)]
    layers += [BasicBlock(planes, planes, 1, None, dim) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class UNet(nn.Module):
    """The official generic UNet (bottom/head filters empty). Children are named f'{prefix}{scale}_{idx}'
    with the scale doubling after each encoder block and halving after each decoder block (labels only).

    Decoder block: [ConvTranspose(k3 s2 p1 op1), Conv(2f -> f) after concat([upsampled, skip]), optional
    res blocks]; no BN or activation after the first two. forward returns dec_out[-multi_scale:] (a list) or,
    with multi_scale == 1, the last output.
    """

    def __init__(self, inplanes, enc, dec, initial_scale, filters, prefix, dim):
        super().__init__()
        convT = nn.ConvTranspose2d if dim == 2 else nn.ConvTranspose3d
        scale, idx, prev = initial_scale, 0, inplanes
        self.enc_blocks = nn.ModuleDict()
        for i, f in enumerate(filters):
            self.enc_blocks[f"{prefix}{scale}_{idx}"] = make_layer(prev, f, enc, 1 if i == 0 else 2, dim)
            prev, scale, idx = f, scale * 2, idx + 1
        self.dec_blocks = nn.ModuleDict()
        for f in filters[-2::-1]:
            parts = [
                convT(prev, f, 3, stride=2, padding=1, output_padding=1, bias=False),
                _conv(dim, 2 * f, f, 3, stride=1, padding=1),
            ]
            if dec > 0:
                parts.append(make_layer(f, f, dec, 1, dim))
            self.dec_blocks[f"{prefix}{scale}_{idx}"] = nn.ModuleList(parts)
            prev, scale, idx = f, scale // 2, idx + 1

    def forward(self, x, multi_scale=1):
        enc_out = []
        for block in self.enc_blocks.values():
            x = block(x)
            enc_out.append(x)
        dec_out = [x]
        for i, parts in enumerate(self.dec_blocks.values()):
            x = parts[0](x)
            x = torch.cat([x, enc_out[-2 - i]], dim=1)  # upsampled first
            for p in parts[1:]:
                x = p(x)
            dec_out.append(x)
        return x if multi_scale == 1 else dec_out[-multi_scale:]


# ----------------------------------------------------------------------------------------------------------
# Network parts (`FeatExt`, `Reg`, `RegPair`, `UncertNet`, `RegFuse` of the official `model_cas.py`)


class FeatExt(nn.Module):
    """[N, 3, H, W] -> [feat_1/8, feat_1/4, feat_1/2], each [N, 32, H/s, W/s]."""

    def __init__(self):
        super().__init__()
        self.init_conv = nn.Sequential(nn.Conv2d(3, 16, 5, 2, 2, bias=False), nn.BatchNorm2d(16), nn.ReLU())
        self.unet = UNet(16, 2, 1, 2, [32, 64, 128], "2d", 2)
        self.final_conv_1 = nn.Conv2d(128, 32, 3, 1, 1, bias=False)
        self.final_conv_2 = nn.Conv2d(64, 32, 3, 1, 1, bias=False)
        self.final_conv_3 = nn.Conv2d(32, 32, 3, 1, 1, bias=False)

    def forward(self, x):
        bottom, dec1, dec2 = self.unet(self.init_conv(x), multi_scale=3)
        return [self.final_conv_1(bottom), self.final_conv_2(dec1), self.final_conv_3(dec2)]


class Reg(nn.Module):
    """Pair regularisation: [B, 8, D, h, w] cost -> [B, 8, D, h, w] latent volume (linear output)."""

    def __init__(self):
        super().__init__()
        self.unet = UNet(8, 1, 0, 4, [8, 16], "reg1", 3)

    def forward(self, x):
        return self.unet(x)


class RegPair(nn.Module):
    """[B, 8, D, h, w] latent -> [B, D, h, w] pair score (higher = more probable)."""

    def __init__(self):
        super().__init__()
        self.final_conv = nn.Conv3d(8, 1, 3, 1, 1, bias=False)

    def forward(self, x):
        return self.final_conv(x).squeeze(1)


class RegFuse(nn.Module):
    """[B, 8, D, h, w] fused latent -> [B, D, h, w] score."""

    def __init__(self):
        super().__init__()
        self.unet = UNet(8, 1, 0, 4, [8, 16], "reg2", 3)
        self.final_conv = nn.Conv3d(8, 1, 3, 1, 1, bias=False)

    def forward(self, x):
        return self.final_conv(self.unet(x)).squeeze(1)


class UncertNet(nn.Module):
    """[B, 1, h, w] entropy -> [S (log-uncertainty), occ logit], each [B, 1, h, w]."""

    def __init__(self, num_heads=2):
        super().__init__()
        self.conv1 = nn.Sequential(nn.Conv2d(1, 8, 3, 1, 1, bias=False), nn.BatchNorm2d(8), nn.ReLU())
        self.conv2 = nn.Sequential(nn.Conv2d(8, 8, 3, 1, 1, bias=False), nn.BatchNorm2d(8), nn.ReLU())
        self.head_convs = nn.ModuleList([nn.Conv2d(8, 1, 3, 1, 1, bias=False) for _ in range(num_heads)])

    def forward(self, x):
        out = self.conv2(self.conv1(x))
        out = out + x  # official: in-place `out += x` (breaks autograd on modern torch; same values)
        return [head(out) for head in self.head_convs]


class GNRefine(nn.Module):
    """Only the frozen Sobel weight of the (disabled) Gauss-Newton refinement: it is in the checkpoint."""

    def __init__(self):
        super().__init__()
        self.sobel_conv = nn.Conv2d(32, 64, 3, 1, 1, groups=32, bias=False)
        sobel_x = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
        sobel_y = torch.tensor([[-1.0, -2.0, -1.0], [0.0, 0.0, 0.0], [1.0, 2.0, 1.0]])
        with torch.no_grad():
            self.sobel_conv.weight.copy_(torch.stack([sobel_x, sobel_y] * 32).unsqueeze(1))  # [64, 1, 3, 3]
        self.sobel_conv.weight.requires_grad_(False)


# ----------------------------------------------------------------------------------------------------------
# Geometry (the official `homography.py`)


def scale_camera(cam, scale):
    """cam [B, 2, 4, 4] -> copy with fx, fy, cx, cy multiplied by `scale`."""
    cam = cam.clone()
    cam[:, 1, :2, :3] = cam[:, 1, :2, :3] * scale
    return cam


def pixel_grid(h, w, dtype=torch.float32, device=None):
    """[h, w, 3, 1] homogeneous pixel centres (col + 0.5, row + 0.5, 1)."""
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=dtype, device=device) + 0.5,
        torch.arange(w, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).unsqueeze(-1)


def homographies(ref_cam, src_cam, depth):
    """Plane-sweep homographies ref -> src per (depth, pixel).

    ref_cam, src_cam [B, 2, 4, 4] (K already at the feature resolution); depth [B, D, h', w'] with h', w' = 1
    (stage 1) or the feature size. Returns [B, D, h', w', 3, 3]:
    H(d) = (K_s R_s) (I - (c_s - c_r) n_r^T / (d + 1e-9)) (R_r^T K_r^-1), associated as written
    (c = -R^T t, n_r = third row of R_r, K_r^-1 in the cameras' dtype: float32 in the model).
    """
    R_r, t_r, K_r = ref_cam[:, 0, :3, :3], ref_cam[:, 0, :3, 3:4], ref_cam[:, 1, :3, :3]
    R_s, t_s, K_s = src_cam[:, 0, :3, :3], src_cam[:, 0, :3, 3:4], src_cam[:, 1, :3, :3]
    c_r = -R_r.transpose(1, 2) @ t_r  # [B, 3, 1]
    c_s = -R_s.transpose(1, 2) @ t_s
    n_r = R_r[:, 2:3, :]  # [B, 1, 3]
    outer = ((c_s - c_r) @ n_r)[:, None, None, None]  # [B, 1, 1, 1, 3, 3]
    eye = torch.eye(3, dtype=depth.dtype, device=depth.device)
    middle = eye - outer / (depth[..., None, None] + 1e-9)  # [B, D, h', w', 3, 3]
    left = (K_s @ R_s)[:, None, None, None]
    right = (R_r.transpose(1, 2) @ torch.inverse(K_r))[:, None, None, None]
    return left @ middle @ right


def warp_source(src_feat, ref_cam, src_cam, depth):
    """Differentiable homography warp of a source feature to every hypothesis (official way: src repeated D times).

    src_feat [B, C, h, w]; depth [B, D, h', w'] (h', w' = 1 or h, w). Returns [B, C, D, h, w]. Sampling
    coordinates carry no gradient; the gradient reaches only `src_feat`.
    """
    b, c, h, w = src_feat.shape
    d = depth.shape[1]
    with torch.no_grad():
        hom = homographies(ref_cam, src_cam, depth)  # [B, D, h', w', 3, 3]
        p = hom @ pixel_grid(h, w, hom.dtype, src_feat.device)  # [B, D, h, w, 3, 1]
        p = p.squeeze(-1)
        xy = p[..., :2] / (p[..., 2:3] + 1e-9)  # no z > 0 check (official)
        # Normalised by the coordinate-grid (= ref feature) size, as the official code does.
        norm = torch.tensor([w, h], dtype=xy.dtype, device=xy.device)
        grid = (xy / norm * 2 - 1).clamp(-1.1, 1.1).reshape(b * d, h, w, 2)
    src_rep = src_feat.unsqueeze(1).repeat(1, d, 1, 1, 1).reshape(b * d, c, h, w)
    warped = F.grid_sample(src_rep, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return warped.reshape(b, d, c, h, w).transpose(1, 2)


def group_correlation(ref_vol, warped, groups=GROUPS):
    """[B, C, D, h, w] x2 -> [B, groups, D, h, w]: per-group SUM (no 1/(C/groups)) of ref * warped."""
    b, c, d, h, w = warped.shape
    return (ref_vol * warped).reshape(b, groups, c // groups, d, h, w).sum(2)


def variance_cost(ref_vol, warped_list, groups=GROUPS):
    """Variance over all V+1 views of the features (mean of squares minus square of mean), each group of
    C/groups channels averaged: [B, C, D, h, w] + V x [B, C, D, h, w] -> [B, groups, D, h, w]."""
    n = len(warped_list) + 1
    total, total_sq = ref_vol, ref_vol * ref_vol
    for warped in warped_list:
        total = total + warped
        total_sq = total_sq + warped * warped
    var = total_sq / n - (total / n) ** 2
    b, c, d, h, w = var.shape
    return var.reshape(b, groups, c // groups, d, h, w).mean(2)


# ----------------------------------------------------------------------------------------------------------
# Soft-argmax (the official `model_cas.py`)


def soft_argmax(score, window=None):
    """score [B, D, h, w] -> (E [B, 1, h, w] expected index, prob_map [B, 1, h, w] or None, p [B, D, h, w]).

    p = softmax(score) over D (higher score = more probable); prob_map = sum of p over |k - E| <= window.
    """
    p = F.softmax(score, dim=1)
    idx = torch.arange(score.shape[1], dtype=score.dtype, device=score.device).view(1, -1, 1, 1)
    e = (p * idx).sum(1, keepdim=True)
    prob_map = None
    if window is not None:
        mask = ((idx - e).abs() <= window).to(p.dtype)  # not differentiable (a comparison)
        prob_map = (p * mask).sum(1, keepdim=True)
    return e, prob_map, p


def entropy(p):
    """p [B, D, h, w] -> [B, 1, h, w] = -sum p ln(clamp(p, 1e-9, 1)), not normalised by ln D."""
    return -(p * torch.log(p.clamp(1e-9, 1.0))).sum(1, keepdim=True)


# ----------------------------------------------------------------------------------------------------------
# Stages and the cascade (`Model.forward` of the official `model_cas.py`)


@dataclass
class PairResult:
    depth: torch.Tensor  # [B, 1, h, w]
    log_uncertainty: torch.Tensor  # S, head 0, [B, 1, h, w]
    occ: torch.Tensor  # head 1 logit, [B, 1, h, w] (unused)


@dataclass
class StageResult:
    depth: torch.Tensor  # [B, 1, h, w]
    prob: torch.Tensor  # [B, 1, h, w], window +-2 bins
    expected_index: torch.Tensor  # E [B, 1, h, w] (depth = E * interval + start)
    pairs: list = field(default_factory=list)  # [PairResult] per source (empty for variance)


@dataclass
class ModelOutput:
    features: list  # FeatExt outputs [(V+1)*B, 32, H/s, W/s] for s = 8, 4, 2 (rows ref, src0, src1, ...)
    stages: list  # [StageResult] in config order
    final_depth: torch.Tensor  # last stage's depth
    final_probs: list  # every stage's prob, bilinearly upsampled to the last stage's resolution

    def export_tensor(self):
        """[B, 1 + n_stages, h, w]: final depth then prob_1..prob_n (the TorchScript export's layout)."""
        return torch.cat([self.final_depth] + self.final_probs, dim=1)


class SingleStage(nn.Module):
    """One cascade stage: pair volumes -> reg -> pair depth / entropy -> S -> fusion -> reg_fuse -> depth."""

    def __init__(self, fusion: Fusion):
        super().__init__()
        self.fusion = fusion
        # Registration order = the official state_dict order.
        self.reg = Reg()
        self.reg_fuse = RegFuse()
        self.reg_pair = RegPair()
        self.uncert_net = UncertNet(2)

    def forward(self, ref_feat, src_feats, ref_cam, src_cams, depth_start, depth_interval, depth_num):
        """ref_feat [B, C, h, w]; src_feats V x [B, C, h, w]; cams [B, 2, 4, 4] at the feature resolution;
        depth_start [B, 1, 1, 1] or [B, 1, h, w]; depth_interval [B, 1, 1, 1]."""
        k = torch.arange(depth_num, dtype=ref_feat.dtype, device=ref_feat.device).view(1, -1, 1, 1)
        depth = depth_start + depth_interval * k  # [B, D, 1|h, 1|w]
        ref_vol = ref_feat.unsqueeze(2).repeat(1, 1, depth_num, 1, 1)  # [B, C, D, h, w]
        pairs = []
        if self.fusion == Fusion.VARIANCE:
            fused = variance_cost(ref_vol, [warp_source(f, ref_cam, c, depth) for f, c in zip(src_feats, src_cams)])
        else:
            fused, weight_sum = None, None
            for src_feat, src_cam in zip(src_feats, src_cams):  # one source at a time, as the official loop
                w = warp_source(src_feat, ref_cam, src_cam, depth)  # [B, C, D, h, w]
                latent = self.reg(group_correlation(ref_vol, w))  # [B, 8, D, h, w]
                e, _, p = soft_argmax(self.reg_pair(latent))
                pair_depth = e * depth_interval + depth_start
                s, occ = self.uncert_net(entropy(p))
                pairs.append(PairResult(pair_depth, s, occ))
                if self.fusion == Fusion.VISIBILITY:
                    weight = torch.exp(-s).unsqueeze(2)  # [B, 1, 1, h, w]; no epsilon, no clamp, no detach
                    term = weight * latent
                    fused = term if fused is None else fused + term
                    weight_sum = weight if weight_sum is None else weight_sum + weight
                elif self.fusion == Fusion.AVERAGE:
                    fused = latent if fused is None else fused + latent
                else:
                    fused = latent if fused is None else torch.maximum(fused, latent)
            if self.fusion == Fusion.VISIBILITY:
                fused = fused / weight_sum
            elif self.fusion == Fusion.AVERAGE:
                fused = fused / len(src_feats)

        e, prob, _ = soft_argmax(self.reg_fuse(fused), window=PROB_WINDOW)
        return StageResult(e * depth_interval + depth_start, prob, e, pairs)


class VisMVSNet(nn.Module):
    """images [B, V+1, 3, H, W], cams [B, V+1, 2, 4, 4] -> ModelOutput. H, W multiples of 16, depth nums even."""

    def __init__(self, stages=None, fusion: Fusion = Fusion.VISIBILITY):
        super().__init__()
        self.stage_cfg = [list(s) for s in (stages or PAPER_STAGES)]
        for s in self.stage_cfg:
            assert s[0] in FEATURE_SCALES, f"feature scale {s[0]} not in {FEATURE_SCALES}"
        self.feat_ext = FeatExt()
        for i in range(len(self.stage_cfg)):
            self.add_module(f"stage{i + 1}", SingleStage(fusion))
        self.refine = GNRefine()

    def forward(self, images, cams):
        b, n_views = images.shape[:2]
        # One FeatExt batch in the order ref(B), src0(B), src1(B), ... (BN statistics over all of them).
        feats = self.feat_ext(images.transpose(0, 1).reshape(n_views * b, *images.shape[2:]))
        d0 = cams[:, 0, 1, 3, 0].view(b, 1, 1, 1)
        base_interval = cams[:, 0, 1, 3, 1].view(b, 1, 1, 1)

        results, prev_depth = [], None
        for i, (feat_scale, depth_num, interval_scale) in enumerate(self.stage_cfg):
            feat = feats[FEATURE_SCALES.index(feat_scale)]
            views = feat.reshape(n_views, b, *feat.shape[1:])
            h, w = feat.shape[-2:]
            stage_cams = [scale_camera(cams[:, v], 1.0 / feat_scale) for v in range(n_views)]
            interval = base_interval * interval_scale
            if prev_depth is None:
                start = d0
            else:
                up = F.interpolate(prev_depth.detach(), size=(h, w), mode="bilinear", align_corners=False)
                start = up - depth_num * interval / 2  # hypotheses up - D/2*interval ... up + (D/2-1)*interval
            stage = getattr(self, f"stage{i + 1}")
            res = stage(views[0], list(views[1:]), stage_cams[0], stage_cams[1:], start, interval, depth_num)
            results.append(res)
            prev_depth = res.depth

        h, w = results[-1].depth.shape[-2:]
        probs = [
            r.prob if r.prob.shape[-2:] == (h, w)
            else F.interpolate(r.prob, size=(h, w), mode="bilinear", align_corners=False)
            for r in results
        ]
        return ModelOutput(feats, results, results[-1].depth, probs)


# ----------------------------------------------------------------------------------------------------------
# Loss (the loss of the official `model_cas.py`)


def vis_mvsnet_loss(output: ModelOutput, gt, cams, max_d, stage_weights, fusion: Fusion):
    """gt [B, 1, H, W] at the input resolution. Returns (total [], {f'stage{k}.l1'|'.pair_l1'|'.pair_uncert': []}).

    Per stage: gt bilinearly resized (align_corners=False) to the stage size; valid = d0 <= gt_k <= d0 +
    (max_d - 2) * base_interval; errors in units of the BASE interval. Terms: l1 (all fusions), pair_l1
    (all but variance), pair_uncert = mean_v mean_valid(err_v * exp(-S_v) + S_v) (visibility only).
    """
    b = gt.shape[0]
    d0 = cams[:, 0, 1, 3, 0].view(b, 1, 1, 1)
    interval = cams[:, 0, 1, 3, 1].view(b, 1, 1, 1)
    depth_end = d0 + (max_d - 2) * interval
    total, terms = None, {}
    for k, (stage, weight) in enumerate(zip(output.stages, stage_weights), start=1):
        gt_k = F.interpolate(gt, size=stage.depth.shape[-2:], mode="bilinear", align_corners=False)
        valid = (gt_k >= d0) & (gt_k <= depth_end)
        l1 = ((stage.depth - gt_k).abs() / interval)[valid].mean()
        terms[f"stage{k}.l1"] = l1
        stage_loss = l1
        if fusion != Fusion.VARIANCE:
            pair_errs = [(p.depth - gt_k).abs() / interval for p in stage.pairs]
            pair_l1 = sum(err[valid].mean() for err in pair_errs) / len(pair_errs)
            terms[f"stage{k}.pair_l1"] = pair_l1
            stage_loss = stage_loss + pair_l1
            if fusion == Fusion.VISIBILITY:
                pair_uncert = sum(
                    (err * torch.exp(-p.log_uncertainty) + p.log_uncertainty)[valid].mean()
                    for err, p in zip(pair_errs, stage.pairs)
                ) / len(pair_errs)
                terms[f"stage{k}.pair_uncert"] = pair_uncert
                stage_loss = stage_loss + pair_uncert
        total = weight * stage_loss if total is None else total + weight * stage_loss
    return total, terms


# ----------------------------------------------------------------------------------------------------------
# Official key list


def official_keys(path=KEYS_TSV):
    """[(key without 'module.', shape tuple, dtype name)] from state_dict_keys.tsv, in file order."""
    rows = []
    with open(path, newline="") as f:
        for lineno, row in enumerate(csv.reader(f, delimiter="\t"), start=1):
            if len(row) != 3:
                raise ValueError(f"{path}:{lineno}: expected 3 tab-separated fields, got {len(row)}")
            key, shape, dtype = row
            key = key.removeprefix("module.")
            dims = shape.strip("()").replace(" ", "")
            rows.append((key, tuple(int(x) for x in dims.split(",") if x), dtype.removeprefix("torch.")))
    return rows


def check_state_dict_keys(model=None):
    """Raise AssertionError unless the default 3-stage model's state_dict equals the official key list
    (names, order, shapes, dtypes), 368 keys incl. num_batches_tracked."""
    model = model or VisMVSNet()
    ours = [(k, tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in model.state_dict().items()]
    ref = official_keys()
    missing = sorted(set(k for k, _, _ in ref) - set(k for k, _, _ in ours))
    unexpected = sorted(set(k for k, _, _ in ours) - set(k for k, _, _ in ref))
    assert not missing and not unexpected, f"missing {missing}, unexpected {unexpected}"
    assert ours == ref, [(a, b) for a, b in zip(ours, ref) if a != b][:5]
    assert len(ours) == 368, len(ours)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert trainable == 1_162_696, trainable
    return len(ours)


if __name__ == "__main__":
    print(f"state_dict keys match the official list: {check_state_dict_keys()} keys")
