"""Reference of the DTU point-cloud evaluation as DTUeval-python's eval.py (mode `pcd`) computes it,
in NumPy and SciPy (cKDTree in place of scikit-learn's NearestNeighbors, both exact), for the parity
test of `vismvs-eval dtu` (tests/eval_dtu.rs), and a writer of synthetic DTU-format folders.

  dtu_eval_ref.py make --out DIR --scans 1,4 [--seed S] [--scale K]
      writes DIR/Points/stl/stlNNN_total.ply, DIR/ObsMask/ObsMaskN_10.mat (compressed),
      DIR/ObsMask/PlaneN.mat (uncompressed) and a noisy prediction DIR/pred/scanN.ply per scan;
      --scale K multiplies every point count (K = 100: 3M GT points and a 6.2M-point prediction,
      the size of a real DTU scan, for scripts/bench_dtu_eval.sh).
  dtu_eval_ref.py eval --pred P.ply --dataset-dir DIR --scan N --json OUT.json
      the scores (means as eval.py; medians of the same distances, which eval.py does not print).

The one deliberate difference from eval.py: no shuffle before the down-sampling (eval.py shuffles
with an unseeded generator; here the points are visited in file order, as `vismvs-eval dtu` does).
"""
import argparse
import json
import os
import sys

import numpy as np
from scipy.io import loadmat, savemat
from scipy.spatial import cKDTree

PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply_xyz(path):
    """x, y, z of the vertices of a binary little-endian or ASCII PLY whose only (or first)
    element is `vertex` with scalar properties, as float64 (eval.py: open3d's read_point_cloud
    and np.asarray(pcd.points), which are float64)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    fmt, count, props = None, None, []
    for line in header:
        w = line.split()
        if w[:1] == ["format"]:
            fmt = w[1]
        elif w[:1] == ["element"]:
            assert w[1] == "vertex" and count is None, "only a vertex element is read here"
            count = int(w[2])
        elif w[:1] == ["property"]:
            assert w[1] != "list", "list properties are not read here"
            props.append((w[2], PLY_TYPES[w[1]]))
    if fmt == "binary_little_endian":
        rec = np.dtype([(n, "<" + t) for n, t in props])
        v = np.frombuffer(data, dtype=rec, count=count, offset=end)
        return np.stack([v["x"], v["y"], v["z"]], axis=-1).astype(np.float64)
    assert fmt == "ascii", fmt
    names = [n for n, _ in props]
    rows = np.array(data[end:].split(), dtype=np.float64).reshape(count, len(props))
    return rows[:, [names.index("x"), names.index("y"), names.index("z")]]


def evaluate(pred, dataset_dir, scan, downsample_density=0.2, patch_size=60.0, max_dist=20.0):
    """eval.py's steps, in its order, with its names."""
    thresh = downsample_density
    # eval.py: data_pcd = np.asarray(o3d.io.read_point_cloud(args.data).points)
    data_pcd = read_ply_xyz(pred)
    # eval.py: shuffle_rng.shuffle(data_pcd, axis=0) -- left out (file order, see the module doc).
    # eval.py: nn_engine.radius_neighbors(data_pcd, radius=thresh): the points within distance
    # <= thresh (scikit-learn includes the ball's boundary; so does cKDTree.query_ball_point).
    rnn_idxs = cKDTree(data_pcd).query_ball_point(data_pcd, r=thresh)
    mask = np.ones(data_pcd.shape[0], dtype=np.bool_)
    for curr, idxs in enumerate(rnn_idxs):
        if mask[curr]:
            mask[idxs] = 0
            mask[curr] = 1
    data_down = data_pcd[mask]

    # eval.py: masking data pcd
    obs_mask_file = loadmat(f"{dataset_dir}/ObsMask/ObsMask{scan}_10.mat")
    ObsMask, BB, Res = [obs_mask_file[attr] for attr in ["ObsMask", "BB", "Res"]]
    BB = BB.astype(np.float32)
    patch = patch_size
    inbound = ((data_down >= BB[:1] - patch) & (data_down < BB[1:] + patch * 2)).sum(axis=-1) == 3
    data_in = data_down[inbound]
    data_grid = np.around((data_in - BB[:1]) / Res).astype(np.int32)
    grid_inbound = ((data_grid >= 0) & (data_grid < np.expand_dims(ObsMask.shape, 0))).sum(axis=-1) == 3
    data_grid_in = data_grid[grid_inbound]
    in_obs = ObsMask[data_grid_in[:, 0], data_grid_in[:, 1], data_grid_in[:, 2]].astype(np.bool_)
    data_in_obs = data_in[grid_inbound][in_obs]

    # eval.py: read STL pcd, compute data2stl
    stl = read_ply_xyz(f"{dataset_dir}/Points/stl/stl{scan:03}_total.ply")
    dist_d2s, _ = cKDTree(stl).query(data_in_obs, k=1)

    # eval.py: compute stl2data
    ground_plane = loadmat(f"{dataset_dir}/ObsMask/Plane{scan}.mat")["P"]
    stl_hom = np.concatenate([stl, np.ones_like(stl[:, :1])], -1)
    above = (ground_plane.reshape((1, 4)) * stl_hom).sum(-1) > 0
    stl_above = stl[above]
    if len(data_in):
        dist_s2d, _ = cKDTree(data_in).query(stl_above, k=1)
    else:
        dist_s2d = np.full(len(stl_above), np.inf)

    # eval.py: the means of the distances below max_dist
    acc = dist_d2s[dist_d2s < max_dist]
    comp = dist_s2d[dist_s2d < max_dist]
    mean_d2s = float(acc.mean()) if len(acc) else float("nan")
    mean_s2d = float(comp.mean()) if len(comp) else float("nan")
    return {
        "accuracy": mean_d2s,
        "completeness": mean_s2d,
        "overall": (mean_d2s + mean_s2d) / 2,
        "accuracy_median": float(np.median(acc)) if len(acc) else float("nan"),
        "completeness_median": float(np.median(comp)) if len(comp) else float("nan"),
        "counts": {
            "pred_points": int(len(data_pcd)),
            "pred_downsampled": int(len(data_down)),
            "pred_in_bounds": int(len(data_in)),
            "pred_in_mask": int(len(data_in_obs)),
            "accuracy_inliers": int(len(acc)),
            "stl_points": int(len(stl)),
            "stl_above_plane": int(len(stl_above)),
            "completeness_inliers": int(len(comp)),
        },
    }


def write_ply(path, xyz, normals=None, colors=None):
    """Binary little-endian PLY: float x y z [float nx ny nz] [uchar red green blue]."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.zeros(len(xyz), dtype=np.dtype(fields))
    for k, n in enumerate("xyz"):
        rec[n] = xyz[:, k]
    if normals is not None:
        for k, n in enumerate(["nx", "ny", "nz"]):
            rec[n] = normals[:, k]
    if colors is not None:
        for k, n in enumerate(["red", "green", "blue"]):
            rec[n] = colors[:, k]
    kinds = {"<f4": "float", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {len(xyz)}\n"
    header += "".join(f"property {kinds[t]} {n}\n" for n, t in fields) + "end_header\n"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def make_scan(out, scan, rng, scale=1):
    """One synthetic scan: a wavy surface partly below a tilted ground plane, a blocky
    observability mask on a non-integer grid, and a noisy, dense prediction with outliers; every
    point count times `scale`."""
    bb = np.array([[-40.3, -30.7, 500.2], [40.1, 30.4, 559.9]]) + rng.uniform(-1, 1, (1, 3))
    res = 0.8
    dims = np.floor((bb[1] - bb[0]) / res).astype(int) + 1
    # Blocks of 6 cells, about 80 % observed: many mask borders cross the surface.
    coarse = rng.random(dims // 6 + 1) < 0.8
    obs = np.kron(coarse, np.ones((6, 6, 6), dtype=bool))[: dims[0], : dims[1], : dims[2]]

    def surface(n):
        x = rng.uniform(-36, 36, n)
        y = rng.uniform(-27, 27, n)
        z = 530 + 8 * np.sin(x / 9) * np.cos(y / 7)
        return np.stack([x, y, z], -1)

    stl = surface(30000 * scale).astype(np.float32)
    normals = rng.normal(size=stl.shape).astype(np.float32)
    colors = rng.integers(0, 256, size=stl.shape, dtype=np.uint8)
    # Above: P . [x, 1] > 0, i.e. z > 525 - 0.01 x - 0.02 y (the surface dips below it).
    plane = np.array([[0.01, 0.02, 1.0, -525.0]])
    # The prediction: the surface with 0.25 mm noise, dense enough for the 0.2 mm down-sampling to
    # drop many points, 2 % outliers over the box and its margin (some beyond it).
    pred = surface(60000 * scale) + rng.normal(0, 0.25, (60000 * scale, 3))
    outliers = rng.uniform(bb[0] - 70, bb[1] + 130, (1200 * scale, 3))
    # And a shell 12-28 mm off the surface, about half of it beyond the 20 mm outlier distance.
    shell = surface(1000 * scale)
    shell[:, 2] += rng.choice([-1, 1], 1000 * scale) * rng.uniform(12, 28, 1000 * scale)
    pred = np.concatenate([pred, outliers, shell]).astype(np.float32)
    pred = pred[rng.permutation(len(pred))]

    write_ply(f"{out}/Points/stl/stl{scan:03}_total.ply", stl, normals, colors)
    os.makedirs(f"{out}/ObsMask", exist_ok=True)
    savemat(f"{out}/ObsMask/ObsMask{scan}_10.mat", {"BB": bb, "Res": np.array([[res]]), "ObsMask": obs},
            do_compression=True)
    savemat(f"{out}/ObsMask/Plane{scan}.mat", {"P": plane.T}, do_compression=False)
    write_ply(f"{out}/pred/scan{scan}.ply", pred)


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make")
    mk.add_argument("--out", required=True)
    mk.add_argument("--scans", default="1")
    mk.add_argument("--seed", type=int, default=0)
    mk.add_argument("--scale", type=int, default=1)
    ev = sub.add_parser("eval")
    ev.add_argument("--pred", required=True)
    ev.add_argument("--dataset-dir", required=True)
    ev.add_argument("--scan", type=int, required=True)
    ev.add_argument("--json", required=True)
    a = ap.parse_args()
    if a.cmd == "make":
        for k, scan in enumerate(int(s) for s in a.scans.split(",")):
            make_scan(a.out, scan, np.random.default_rng(a.seed + k), a.scale)
    else:
        r = evaluate(a.pred, a.dataset_dir, a.scan)
        with open(a.json, "w") as f:
            json.dump(r, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
