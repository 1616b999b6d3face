#!/usr/bin/env python3
"""Parity of `vismvs-eval tnt` with the Tanks and Temples toolbox's steps run through Open3D.

Makes a synthetic scene in the toolbox's layout (a bumpy surface as the GT, a crop polygon, a
COLMAP trajectory and its `_trans.txt`, a noisy reconstruction with holes and outliers in a frame
of its own, with its trajectory), then computes what the toolbox's `run.py` computes with
Open3D's own functions (`crop_point_cloud`, `voxel_down_sample`, `compute_point_cloud_distance`,
`registration_icp`, `registration_ransac_based_on_correspondence`, as `registration.py` and
`evaluation.py` call them) and compares with `vismvs-eval tnt` on the same files:

1. identity alignment, no ICP (`EvaluateHisto` alone): precision, recall, the scored point counts
   and the curves;
2. identity alignment with the three ICP stages: the final transformation and the scores;
3. the trajectory alignment (RANSAC) with the ICP stages: the transformations and the scores.

Needs Open3D in the Python that runs it (not the project's .venv), e.g.
    python3 -m venv /tmp/o3d && /tmp/o3d/bin/pip install open3d-cpu
    cargo build --bin vismvs-eval
    /tmp/o3d/bin/python scripts/parity_tnt.py [--bin target/debug/vismvs-eval]
(On a bare Debian, Open3D's import also needs `apt-get install libusb-1.0-0`.) Prints the
differences as JSON and exits non-zero when one exceeds its bound.
"""
import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration


def surface(n, step, rng):
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x = i.ravel() * step + rng.uniform(-step / 3, step / 3, i.size)
    y = j.ravel() * step + rng.uniform(-step / 3, step / 3, i.size)
    z = 0.3 * np.sin(2.1 * x) * np.cos(1.3 * y + 0.4) + 0.2 * x * y
    return np.stack([x, y, z], 1)


def similarity(q, s, t):
    q = np.asarray(q, float) / np.linalg.norm(q)
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = s * r
    m[:3, 3] = t
    return m


def write_log(path, centres):
    with open(path, "w") as f:
        for k, c in enumerate(centres):
            pose = np.eye(4)
            pose[:3, 3] = c
            f.write(f"{k} {k} 0\n")
            for row in pose:
                f.write(" ".join(repr(float(v)) for v in row) + "\n")


def write_ply(path, pts):
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts.astype(np.float32).astype(np.float64))
    o3d.io.write_point_cloud(path, pcd, write_ascii=False)


def make_scene(d, rng):
    gt = surface(400, 0.004, rng)  # 160k points on 1.6 x 1.6
    write_ply(os.path.join(d, "Toy.ply"), gt)
    crop = {
        "class_name": "SelectionPolygonVolume", "version_major": 1, "version_minor": 0,
        "orthogonal_axis": "Z", "axis_min": -0.5, "axis_max": 1.0,
        "bounding_polygon": [[0.1, 0.1, 0], [1.4, 0.2, 0], [1.2, 0.9, 0], [1.5, 1.5, 0],
                             [0.2, 1.3, 0]],
    }
    with open(os.path.join(d, "Toy.json"), "w") as f:
        json.dump(crop, f)
    gt_trans = similarity([0.95, 0.0, 0.3, 0.1], 1.7, [0.2, 0.4, -0.1])
    np.savetxt(os.path.join(d, "Toy_trans.txt"), gt_trans)
    a = np.arange(60) * 0.25
    centres_gt = np.stack([0.8 + 0.9 * np.cos(a), 0.8 + 0.9 * np.sin(a), 1.5 + 0.02 * np.arange(60)], 1)
    inv_gt = np.linalg.inv(gt_trans)
    centres_col = (inv_gt[:3, :3] @ centres_gt.T).T + inv_gt[:3, 3]
    write_log(os.path.join(d, "Toy_COLMAP_SfM.log"), centres_col)
    # The reconstruction: a noisy subset with a hole and outliers, in the GT frame ...
    keep = rng.random(len(gt)) < 0.7
    hole = np.linalg.norm(gt[:, :2] - [0.7, 0.7], axis=1) < 0.2
    pred = gt[keep & ~hole] + rng.normal(0, 0.002, (int((keep & ~hole).sum()), 3))
    outliers = rng.uniform([0, 0, -0.3], [1.6, 1.6, 0.8], (5000, 3))
    pred = np.concatenate([pred, outliers])
    write_ply(os.path.join(d, "pred_gt_frame.ply"), pred)
    # ... and in a frame of its own, with its (noisy) trajectory.
    truth = similarity([0.9, -0.2, 0.1, 0.35], 0.6, [-0.3, 0.25, 0.15])
    to_pred = np.linalg.inv(truth)
    pred_own = (to_pred[:3, :3] @ pred.T).T + to_pred[:3, 3]
    write_ply(os.path.join(d, "pred.ply"), pred_own)
    cams = (to_pred[:3, :3] @ centres_gt.T).T + to_pred[:3, 3] + rng.normal(0, 0.005, centres_gt.shape)
    cams[[3, 17, 40]] += 2.0  # three cameras far off
    write_log(os.path.join(d, "pred.log"), cams)
    return truth


# --- the toolbox's steps with Open3D ---------------------------------------------------------

def read_log_centres(path):
    with open(path) as f:
        rows = [l.split() for l in f if l.strip()]
    return np.array([[float(rows[5 * k + 1 + i][3]) for i in range(3)] for k in range(len(rows) // 5)])


def crop_and_downsample(pcd, vol, method, voxel_size=0.01, trans=np.identity(4)):
    c = copy.deepcopy(pcd)
    c.transform(trans)
    c = vol.crop_point_cloud(c)
    if method == "voxel":
        return c.voxel_down_sample(voxel_size)
    if len(c.points) > 4e6:
        return c.uniform_down_sample(int(round(len(c.points) / 4e6)))
    return c


def icp_stage(pcd, gt, init, vol, method, voxel, thr):
    s = crop_and_downsample(pcd, vol, method, voxel, init)
    t = crop_and_downsample(gt, vol, method, voxel)
    r = reg.registration_icp(s, t, thr, np.identity(4), reg.TransformationEstimationPointToPoint(True),
                             reg.ICPConvergenceCriteria(1e-6, 20))
    return np.matmul(r.transformation, init)


def toolbox(d, ply, tau, log=None, refine=True, seed=None):
    if seed is not None:
        o3d.utility.random.seed(seed)
    pcd = o3d.io.read_point_cloud(os.path.join(d, ply))
    gt = o3d.io.read_point_cloud(os.path.join(d, "Toy.ply"))
    vol = o3d.visualization.read_selection_polygon_volume(os.path.join(d, "Toy.json"))
    trans = np.identity(4)
    if log is not None:
        gt_trans = np.loadtxt(os.path.join(d, "Toy_trans.txt"))
        col = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_log_centres(os.path.join(d, "Toy_COLMAP_SfM.log"))))
        col.transform(gt_trans)
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_log_centres(os.path.join(d, log))))
        corres = o3d.utility.Vector2iVector(np.asarray([[k, k] for k in range(len(col.points))]))
        rr = reg.RANSACConvergenceCriteria()
        rr.max_iteration = 100000
        r = reg.registration_ransac_based_on_correspondence(
            src, col, corres, 0.2, reg.TransformationEstimationPointToPoint(True), 6, [], rr)
        trans = r.transformation
    ransac = trans.copy()
    if refine:
        trans = icp_stage(pcd, gt, trans, vol, "voxel", tau, tau * 80)
        trans = icp_stage(pcd, gt, trans, vol, "voxel", tau / 2, tau * 20)
        trans = icp_stage(pcd, gt, trans, vol, "uniform", None, 2 * tau)
    s = copy.deepcopy(pcd)
    s.transform(trans)
    s = vol.crop_point_cloud(s).voxel_down_sample(tau / 2)
    t = vol.crop_point_cloud(gt).voxel_down_sample(tau / 2)
    d1 = np.asarray(s.compute_point_cloud_distance(t))
    d2 = np.asarray(t.compute_point_cloud_distance(s))
    precision = float(np.mean(d1 < tau))
    recall = float(np.mean(d2 < tau))
    bins = np.arange(0, tau * 5, tau / 100)
    cum_s = np.cumsum(np.histogram(d1, bins)[0]) / len(d1)
    cum_t = np.cumsum(np.histogram(d2, bins)[0]) / len(d2)
    return {
        "precision": precision, "recall": recall,
        "fscore": 2 * precision * recall / (precision + recall),
        "pred_evaluated": len(s.points), "gt_evaluated": len(t.points),
        "transformation": trans, "ransac": ransac, "cum_p": cum_s, "cum_r": cum_t,
    }


def ours(binary, d, ply, tau, log=None, refine=True):
    out = os.path.join(d, "ours.json")
    cmd = [binary, "tnt", "--pred", os.path.join(d, ply), "--dataset-dir", d, "--scene", "Toy",
           "--tau", str(tau), "--json", out, "--plot", os.path.join(d, "pr.png")]
    if log:
        cmd += ["--log", os.path.join(d, log)]
    if not refine:
        cmd.append("--no-refine")
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with open(out) as f:
        return json.load(f)


def compare(name, a, b):
    row = {
        "case": name,
        "precision": {"ours": b["precision"], "toolbox": a["precision"]},
        "recall": {"ours": b["recall"], "toolbox": a["recall"]},
        "d_precision": abs(a["precision"] - b["precision"]),
        "d_recall": abs(a["recall"] - b["recall"]),
        "d_fscore": abs(a["fscore"] - b["fscore"]),
        "evaluated_pred": {"ours": b["pred_evaluated"], "toolbox": a["pred_evaluated"]},
        "evaluated_gt": {"ours": b["gt_evaluated"], "toolbox": a["gt_evaluated"]},
        "d_transformation": float(np.abs(np.asarray(b["transformation"]) - a["transformation"]).max()),
    }
    n = min(len(a["cum_p"]), len(b["curves"]["precision"]))
    row["d_curves"] = float(max(np.abs(np.asarray(b["curves"]["precision"][:n]) - a["cum_p"][:n]).max(),
                                np.abs(np.asarray(b["curves"]["recall"][:n]) - a["cum_r"][:n]).max()))
    row["curve_lengths"] = {"ours": len(b["curves"]["precision"]), "toolbox": len(a["cum_p"])}
    if b.get("trajectory"):
        row["d_ransac"] = float(np.abs(np.asarray(b["trajectory"]["transformation"]) - a["ransac"]).max())
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/debug/vismvs-eval")
    ap.add_argument("--tau", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--png", help="keep the curves' PNG of the trajectory case here")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        truth = make_scene(d, rng)
        tau = args.tau
        rows.append(compare("identity, no ICP", toolbox(d, "pred_gt_frame.ply", tau, refine=False),
                            ours(args.bin, d, "pred_gt_frame.ply", tau, refine=False)))
        rows.append(compare("identity + ICP", toolbox(d, "pred_gt_frame.ply", tau),
                            ours(args.bin, d, "pred_gt_frame.ply", tau)))
        t = toolbox(d, "pred.ply", tau, log="pred.log")
        o = ours(args.bin, d, "pred.ply", tau, log="pred.log")
        row = compare("trajectory + ICP", t, o)
        row["d_truth_ours"] = float(np.abs(np.asarray(o["transformation"]) - truth).max())
        row["d_truth_open3d"] = float(np.abs(t["transformation"] - truth).max())
        if args.png:
            import shutil
            shutil.copy(os.path.join(d, "pr.png"), args.png)
        # The toolbox's own spread: its RANSAC under other seeds.
        runs = [toolbox(d, "pred.ply", tau, log="pred.log", seed=k) for k in range(4)]
        row["toolbox_seeds_precision"] = [min(r["precision"] for r in runs), max(r["precision"] for r in runs)]
        row["toolbox_seeds_recall"] = [min(r["recall"] for r in runs), max(r["recall"] for r in runs)]
        rows.append(row)
    print(json.dumps(rows, indent=1))
    bad = [r["case"] for r in rows if max(r["d_precision"], r["d_recall"]) > 2e-3]
    if bad:
        print("over 2e-3:", bad, file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
