"""A PyTorch re-implementation of the official Vis-MVSNet fusion (fusion.py at commit a69f387),
written from its description in docs/fusion.md ("--mode official"), for tests/fusion_official.rs.

It reads an inference output folder (%08d_flow3.pfm, %08d_flow{1,2,3}_prob.pfm,
cam_%08d_flow3.txt) and a pair file, takes the colours from raw RGB dumps (%08d.rgb, h*w*3
bytes, written by the Rust test from the same JPEGs, so that no JPEG decoder is needed here) and
writes the fused cloud as a binary PLY (x y z nx ny nz float, red green blue uchar).

Every step is a torch float32 operation of the official script, in its order; the normals are
Open3D's estimate_normals() (30 nearest neighbours, PCA) computed with torch in float64 and
turned towards the camera as the official script does.

Usage: fusion_official_ref.py --data D --pair P --rgb R --out cloud.ply [--view 10]
       [--vthresh 4] [--pthresh .8,.7,.8]
"""
import argparse
import os

import numpy as np
import torch


def read_pfm(path):
    with open(path, 'rb') as f:
        kind = f.readline().strip()
        assert kind in (b'Pf', b'PF'), path
        w, h = (int(t) for t in f.readline().split())
        scale = float(f.readline().strip())
        data = np.fromfile(f, dtype='<f4' if scale < 0 else '>f4')
    channels = 3 if kind == b'PF' else 1
    data = data.reshape(h, w, channels) if channels == 3 else data.reshape(h, w)
    return np.flipud(data).astype(np.float32).copy()  # PFM rows run bottom to top


def read_cam(path):
    """The official 2x4x4 layout: [0] extrinsic, [1][:3,:3] intrinsic."""
    words = open(path).read().split()
    cam = np.zeros((2, 4, 4))
    e = words.index('extrinsic') + 1
    k = words.index('intrinsic') + 1
    cam[0] = np.array([float(t) for t in words[e:e + 16]]).reshape(4, 4)
    cam[1, :3, :3] = np.array([float(t) for t in words[k:k + 9]]).reshape(3, 3)
    return cam


def read_pair(path, min_views):
    """The pair file's views with at least min_views sources, in file order."""
    tokens = open(path).read().split()
    n = int(tokens[0])
    pos = 1
    order, pairs = [], {}
    for _ in range(n):
        ref = int(tokens[pos])
        m = int(tokens[pos + 1])
        srcs = [int(tokens[pos + 2 + 2 * j]) for j in range(m)]
        pos += 2 + 2 * m
        if m < min_views:
            continue
        order.append(ref)
        pairs[ref] = srcs
    return order, pairs


def pixel_grid(h, w):  # get_pixel_grids: hw31, centres at +0.5
    xs = (torch.arange(w, dtype=torch.float32) + 0.5).repeat(h, 1)
    ys = (torch.arange(h, dtype=torch.float32) + 0.5).repeat(w, 1).t()
    return torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).unsqueeze(-1)


def img2cam(pix, depth, cam):  # idx_img2cam: nhw31, n1hw -> nhw41
    p = cam[:, 1:2, :3, :3].unsqueeze(1).inverse() @ pix
    p = p / (p[..., -1:, :] + 1e-9) * depth.permute(0, 2, 3, 1).unsqueeze(4)
    return torch.cat([p, torch.ones_like(p[..., -1:, :])], dim=-2)


def cam2world(p, cam):  # idx_cam2world
    q = cam[:, 0:1, ...].unsqueeze(1).inverse() @ p
    return q / (q[..., -1:, :] + 1e-9)


def world2cam(p, cam):  # idx_world2cam
    q = cam[:, 0:1, ...].unsqueeze(1) @ p
    return q / (q[..., -1:, :] + 1e-9)


def cam2img(p, cam):  # idx_cam2img
    q = p[..., :3, :] / (p[..., 3:4, :] + 1e-9)
    q = cam[:, 1:2, :3, :3].unsqueeze(1) @ q
    return q / (q[..., -1:, :] + 1e-9)


def sample_at_projection(src_map, dst_depth, src_cam, dst_cam):  # project_img
    h, w = src_map.shape[-2:]
    pix = pixel_grid(h, w).unsqueeze(0)
    to_src = cam2img(world2cam(cam2world(img2cam(pix, dst_depth, dst_cam), dst_cam), src_cam), src_cam)
    gx = to_src[..., 0, 0] / w
    gy = to_src[..., 1, 0] / h
    grid = (torch.stack([gx, gy], dim=-1) * 2 - 1).clamp(-1.1, 1.1)
    inside = ((grid[..., 0] >= -1) & (grid[..., 0] <= 1) & (grid[..., 1] >= -1) & (grid[..., 1] <= 1))
    inside = inside.to(src_map.dtype).unsqueeze(1)
    sampled = torch.nn.functional.grid_sample(src_map, grid, mode='bilinear', padding_mode='zeros',
                                              align_corners=False)
    return sampled, inside


def photometric(probs, thresholds):  # prob_filter: 13hw -> 11hw bool
    t = torch.tensor(thresholds, dtype=probs.dtype).view(1, -1, 1, 1)
    passed = (probs > t).to(probs.dtype)
    return passed.sum(dim=1, keepdim=True) >= (len(thresholds) - 0.1)


def reproject(ref_depth, srcs_depth, ref_cam, srcs_cam):  # get_reproj, the 4-channel version
    n, v, _, h, w = srcs_depth.shape
    sd = srcs_depth.view(n * v, 1, h, w)
    valid = (sd > 1e-9).to(sd.dtype)
    sc = srcs_cam.view(n * v, 2, 4, 4)
    rd = ref_depth.unsqueeze(1).repeat(1, v, 1, 1, 1).view(n * v, 1, h, w)
    rc = ref_cam.unsqueeze(1).repeat(1, v, 1, 1, 1).view(n * v, 2, 4, 4)
    pix = pixel_grid(h, w).unsqueeze(0)
    in_ref_cam = world2cam(cam2world(img2cam(pix, sd, sc), sc), rc)
    in_ref_img = cam2img(in_ref_cam, rc)
    xydv = torch.cat([in_ref_img[..., :2, 0], in_ref_cam[..., 2:3, 0], valid.permute(0, 2, 3, 1)],
                     dim=-1).permute(0, 3, 1, 2)
    sampled, inside = sample_at_projection(xydv, rd, sc, rc)
    return sampled.view(n, v, 4, h, w)[:, :, :3], (inside * sampled[:, 3:]).view(n, v, 1, h, w)


def agreement(ref_depth, xyd, inside, px, rel, vthresh):  # vis_filter
    n, v, _, h, w = xyd.shape
    xy = pixel_grid(h, w).permute(3, 2, 0, 1).unsqueeze(1)[:, :, :2]
    close = (xyd[:, :, :2] - xy).norm(dim=2, keepdim=True) < px
    r = ref_depth.unsqueeze(1)
    z = xyd[:, :, 2:]
    similar = (r - z).abs() < (torch.max(r, z) * rel)
    weights = inside * close.to(ref_depth.dtype) * similar.to(ref_depth.dtype)
    return weights, weights.sum(dim=1) >= (vthresh - 1.1)


def mean_depth(ref_depth, xyd, weights):  # ave_fusion
    return ((xyd[:, :, 2:] * weights).sum(dim=1) + ref_depth) / (weights.sum(dim=1) + 1)


def median_depth(ref_depth, xyd, weights, mask):  # med_fusion
    values = torch.cat([xyd[:, :, 2:] * weights, ref_depth.unsqueeze(1)], dim=1)
    index = ((weights.sum(dim=1, keepdim=True) + 1) // 2).long()
    return values.sort(dim=1, descending=True)[0].gather(dim=1, index=index).squeeze(1) * mask


def knn_normals(points, dirs, k=30, chunk=512):
    """Open3D estimate_normals(): PCA over the k nearest neighbours (itself included), then
    turned towards the camera (kept where normal . dir > 0, negated elsewhere)."""
    p = points.double()
    n = p.shape[0]
    if n < 3:
        raw = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).repeat(n, 1)
    else:
        k = min(k, n)
        raw = torch.empty(n, 3, dtype=torch.float64)
        for s in range(0, n, chunk):
            q = p[s:s + chunk]
            d = torch.cdist(q, p, compute_mode='donot_use_mm_for_euclid_dist')
            idx = d.topk(k, dim=1, largest=False).indices
            nb = p[idx]  # c k 3
            centred = nb - nb.mean(dim=1, keepdim=True)
            cov = centred.transpose(1, 2) @ centred / k
            raw[s:s + chunk] = torch.linalg.eigh(cov).eigenvectors[:, :, 0]
    same = (raw * dirs.double()).sum(-1, keepdim=True) > 0
    return raw * (same.double() * 2 - 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--data', required=True)
    ap.add_argument('--pair', required=True)
    ap.add_argument('--rgb', required=True)
    ap.add_argument('--out', required=True)
    ap.add_argument('--view', type=int, default=10)
    ap.add_argument('--vthresh', type=int, default=4)
    ap.add_argument('--pthresh', default='.8,.7,.8')
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    pthresh = [float(t) for t in args.pthresh.split(',')]

    order, pairs = read_pair(args.pair, args.view)
    views = {}
    for i in order:
        depth = torch.from_numpy(read_pfm(os.path.join(args.data, f'{i:08}_flow3.pfm')))[None, None]
        probs = torch.from_numpy(np.stack([read_pfm(os.path.join(args.data, f'{i:08}_flow{s}_prob.pfm'))
                                           for s in (1, 2, 3)]))[None]
        cam = torch.from_numpy(read_cam(os.path.join(args.data, f'cam_{i:08}_flow3.txt'))).float()[None]
        mask = photometric(probs, pthresh)
        views[i] = {'depth': depth * mask, 'mask': mask, 'cam': cam}

    def sources(i):  # later official versions: the listed views that are fused, the first --view
        return [s for s in pairs[i] if s in views][:args.view]

    for kind in ('median', 'average', 'check'):
        new = {}
        for i in order:
            ref = views[i]
            srcs = sources(i)
            sd = torch.stack([views[s]['depth'] for s in srcs], dim=1)
            sc = torch.stack([views[s]['cam'] for s in srcs], dim=1)
            xyd, inside = reproject(ref['depth'], sd, ref['cam'], sc)
            weights, mask = agreement(ref['depth'], xyd, inside, 1, 0.01, args.vthresh)
            if kind == 'median':
                d = median_depth(ref['depth'], xyd, weights, mask)
            elif kind == 'average':
                d = mean_depth(ref['depth'], xyd, weights)
            else:
                d = None
            new[i] = (d, mask)
        for i in order:
            d, mask = new[i]
            views[i]['mask'] = views[i]['mask'] & mask
            base = views[i]['depth'] if d is None else d
            views[i]['depth'] = base * views[i]['mask']

    all_p, all_c, all_d = [], [], []
    for i in order:
        v = views[i]
        h, w = v['depth'].shape[-2:]
        pts = cam2world(img2cam(pixel_grid(h, w).unsqueeze(0), v['depth'], v['cam']), v['cam'])[..., :3, 0]
        centre = (-v['cam'][:, 0, :3, :3].transpose(-2, -1) @ v['cam'][:, 0, :3, 3:])[..., 0]
        to_cam = centre.reshape(-1, 1, 1, 3) - pts
        m = v['mask'].squeeze(1)
        rgb = np.fromfile(os.path.join(args.rgb, f'{i:08}.rgb'), dtype=np.uint8).reshape(h, w, 3)
        rgb = torch.from_numpy(rgb.copy()).float().unsqueeze(0)
        all_p.append(pts[m])
        all_d.append(to_cam[m])
        # colours / 255 in float32, then Open3D's writer: x 255 in double, truncated to uchar
        all_c.append(((rgb[m] / 255).double() * 255).clamp(0, 255).to(torch.uint8))
    p = torch.cat(all_p)
    c = torch.cat(all_c)
    normals = knn_normals(p, torch.cat(all_d)).float()

    rec = np.zeros(p.shape[0], dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('nx', '<f4'), ('ny', '<f4'),
                                       ('nz', '<f4'), ('red', 'u1'), ('green', 'u1'), ('blue', 'u1')])
    for k, name in enumerate(('x', 'y', 'z')):
        rec[name] = p[:, k].numpy()
    for k, name in enumerate(('nx', 'ny', 'nz')):
        rec[name] = normals[:, k].numpy()
    for k, name in enumerate(('red', 'green', 'blue')):
        rec[name] = c[:, k].numpy()
    header = ('ply\nformat binary_little_endian 1.0\nelement vertex %d\n' % p.shape[0]
              + ''.join(f'property float {n}\n' for n in ('x', 'y', 'z', 'nx', 'ny', 'nz'))
              + ''.join(f'property uchar {n}\n' for n in ('red', 'green', 'blue')) + 'end_header\n')
    with open(args.out, 'wb') as f:
        f.write(header.encode())
        f.write(rec.tobytes())
    print(f'{p.shape[0]} points')


if __name__ == '__main__':
    main()
