"""Self-test of the PyTorch reference (seconds): .venv/bin/python tests/parity/test_reference.py

Known answers and identities, independent of the fixtures: the official key list, the plane-sweep homography
against back-project-then-project, soft-argmax of one-hot volumes, the variance of identical views, the Sobel
kernels, and a round trip through scripts/convert_checkpoint.py.
"""

import contextlib
import io
import os
import sys
import tempfile
from collections import OrderedDict

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "..", "scripts"))
import convert_checkpoint  # noqa: E402
from make_fixtures import make_cams  # noqa: E402
from vismvsnet_ref import (  # noqa: E402
    Fusion, VisMVSNet, check_state_dict_keys, homographies, pixel_grid, scale_camera, soft_argmax,
    variance_cost, warp_source,
)


def test_state_dict_keys():
    assert check_state_dict_keys() == 368
    single = VisMVSNet([[4, 32, 1]]).state_dict()
    assert not any(k.startswith(("stage2.", "stage3.")) for k in single) and len(single) == 127 + 80 + 1


def test_homography_matches_backprojection():
    gen = torch.Generator().manual_seed(0)
    cams = make_cams(gen, [[8, 16, 4], [4, 8, 2], [2, 8, 1]]).double()[0]  # [V+1, 2, 4, 4]
    ref, src = scale_camera(cams[0:1], 0.25), scale_camera(cams[1:2], 0.25)
    h, w = 16, 20
    depth = torch.linspace(2.0, 4.5, 6, dtype=torch.float64).view(1, 6, 1, 1) + 0.3 * torch.rand(
        1, 6, h, w, generator=gen, dtype=torch.float64)
    hom = homographies(ref, src, depth)  # [1, D, h, w, 3, 3]
    pix = pixel_grid(h, w).double()  # [h, w, 3, 1]
    p = (hom @ pix).squeeze(-1)
    got = p[..., :2] / (p[..., 2:3] + 1e-9)
    # Back-project at depth d along the ref z-axis (pixel centres at +0.5), then project into src.
    K_r, E_r, K_s, E_s = ref[0, 1, :3, :3], ref[0, 0], src[0, 1, :3, :3], src[0, 0]
    x_cam = depth[..., None] * (torch.inverse(K_r) @ pix.squeeze(-1).unsqueeze(-1)).squeeze(-1)  # [1, D, h, w, 3]
    x_world = (torch.inverse(E_r)[:3, :3] @ x_cam.unsqueeze(-1)).squeeze(-1) + torch.inverse(E_r)[:3, 3]
    x_src = (E_s[:3, :3] @ x_world.unsqueeze(-1)).squeeze(-1) + E_s[:3, 3]
    q = (K_s @ x_src.unsqueeze(-1)).squeeze(-1)
    want = q[..., :2] / q[..., 2:3]
    err = (got - want).abs().max().item()
    assert err < 1e-4, err
    # The float32 path used by the model agrees too (to float32 precision).
    p32 = (homographies(ref.float(), src.float(), depth.float()) @ pixel_grid(h, w)).squeeze(-1)
    err32 = (p32[..., :2] / (p32[..., 2:3] + 1e-9) - want).abs().max().item()
    assert err32 < 1e-3, err32


def test_fixture_cameras_are_consistent():
    """Sources: small rotations (< 10 deg) toward the scene centre, which projects near every image centre."""
    cams = make_cams(torch.Generator().manual_seed(5), [[8, 16, 4]]).double()[0]
    target = torch.tensor([0.0, 0.0, 3.0, 1.0], dtype=torch.float64)
    for cam in cams:
        R = cam[0, :3, :3]
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6) and torch.det(R) > 0
        angle = torch.rad2deg(torch.arccos(((torch.trace(R) - 1) / 2).clamp(-1, 1))).item()
        assert angle < 10, angle
        x = cam[1, :3, :3] @ (cam[0] @ target)[:3]
        assert x[2] > 2 and (x[:2] / x[2] - torch.tensor([40.0, 32.0], dtype=torch.float64)).abs().max() < 4


def test_warp_identity_camera():
    """Warping with src = ref camera reproduces the feature at every depth (pixel centres hit exactly)."""
    gen = torch.Generator().manual_seed(1)
    cam = scale_camera(make_cams(gen, [[8, 16, 4]])[:, 0], 0.25)
    feat = torch.randn(1, 4, 16, 20, generator=gen)
    depth = torch.linspace(2.0, 4.0, 5).view(1, 5, 1, 1)
    warped = warp_source(feat, cam, cam, depth)  # [1, C, D, h, w]
    err = (warped - feat.unsqueeze(2)).abs().max().item()
    assert err < 1e-4, err


def test_soft_argmax_one_hot():
    d, h, w = 16, 3, 4
    idx = torch.randint(0, d, (1, h, w), generator=torch.Generator().manual_seed(2))
    score = F.one_hot(idx, d).permute(0, 3, 1, 2).float() * 100.0  # softmax ~ one-hot
    e, prob, p = soft_argmax(score, window=2)
    assert (e.squeeze(1) - idx.float()).abs().max() < 1e-4
    assert (prob - 1).abs().max() < 1e-4
    # Uniform scores: E = (D-1)/2, window +-2 covers 4 bins (7.5 +- 2 -> 6, 7, 8, 9).
    e, prob, _ = soft_argmax(torch.zeros(1, d, 1, 1), window=2)
    assert abs(e.item() - 7.5) < 1e-5 and abs(prob.item() - 4 / d) < 1e-6


def test_variance_of_identical_views_is_zero():
    x = torch.randn(1, 32, 4, 5, 6, generator=torch.Generator().manual_seed(3))
    var = variance_cost(x, [x.clone(), x.clone()])
    assert var.shape == (1, 8, 4, 5, 6) and var.abs().max() < 1e-5
    y = x + 1.0  # two views x, x+1: variance 1/4 in every channel
    assert (variance_cost(x, [y]) - 0.25).abs().max() < 1e-4


def test_sobel_kernels():
    wgt = VisMVSNet().refine.sobel_conv.weight
    assert not wgt.requires_grad and wgt.shape == (64, 1, 3, 3)
    assert wgt[0, 0].tolist() == [[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]]
    assert wgt[1, 0].tolist() == [[-1, -2, -1], [0, 0, 0], [1, 2, 1]]
    assert torch.equal(wgt[62], wgt[0]) and torch.equal(wgt[63], wgt[1])


def test_forward_shapes_and_convert_round_trip():
    torch.manual_seed(4)
    model = VisMVSNet([[8, 4, 4], [4, 4, 2], [2, 4, 1]], Fusion.VISIBILITY).eval()
    cams = make_cams(torch.Generator().manual_seed(4), [[8, 4, 4]], 32, 48, 2)
    with torch.no_grad():
        out = model(torch.randn(1, 3, 3, 32, 48), cams)
    assert out.export_tensor().shape == (1, 4, 16, 24)
    assert [f.shape[-2:] for f in out.features] == [(4, 6), (8, 12), (16, 24)]
    with tempfile.TemporaryDirectory() as tmp:
        tar = os.path.join(tmp, "ck.tar")
        state = OrderedDict(("module." + k, v) for k, v in model.state_dict().items())
        torch.save({"global_step": 5, "state_dict": state}, tar, _use_new_zipfile_serialization=False)
        st = os.path.join(tmp, "ck.safetensors")
        assert convert_checkpoint.main([tar, st]) == 0
        loaded = load_file(st)
        assert len(loaded) == 312
        assert all(torch.equal(loaded[k], v) for k, v in model.state_dict().items() if k in loaded)
        del state["module.stage2.reg_pair.final_conv.weight"]
        torch.save(state, tar)
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert convert_checkpoint.main([tar, st]) == 1
        assert "stage2.reg_pair.final_conv.weight" in err.getvalue(), err.getvalue()


if __name__ == "__main__":
    torch.set_num_threads(1)
    tests = [(n, f) for n, f in sorted(globals().items()) if n.startswith("test_") and callable(f)]
    for name, fn in tests:
        fn()
        print(f"ok {name}")
    print(f"{len(tests)} tests passed")
