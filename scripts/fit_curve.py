#!/usr/bin/env python3
"""Fits the held-out accuracy of the synthetic run against its training steps and says where the fit
reaches the targets (docs/training.md, "What the curve predicts").

Two models are fitted to the checkpoints from `--from-step` on (the regime after the warm start):
  log-linear:   m(t) = a + b log2 t              (a constant gain per doubling of the steps)
  power law:    1 - m(t) = c t^-k                 (the error shrinks by a constant factor per doubling)
For the AUROC the power law is fitted to 1 - AUROC likewise. The first is the optimistic reading of
a curve that flattens on a log axis, the second the conservative one; the step at which each reaches
a target bounds what the curve predicts. A leave-one-out spread is printed beside each prediction.

  .venv/bin/python scripts/fit_curve.py [--csv docs/heldout_by_step.csv] [--plot docs/heldout_fit.png]

The CSV has the columns step, weights, l1, less1, less3, auroc (fractions, not percent). The plot
needs matplotlib (`.venv/bin/python -m pip install matplotlib`); without --plot only numpy is used.
"""
import argparse
import csv
import math
import os
import sys
import tempfile

import numpy as np

METRICS = [("less1", "< 1 interval", 0.60), ("less3", "< 3 intervals", 0.85), ("auroc", "occlusion AUROC", 0.90)]


def read_rows(path):
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        sys.exit(f"error: {path}: {e}")
    out = []
    for line, r in enumerate(rows, start=2):
        try:
            out.append({k: float(r[k]) for k in ("step", "less1", "less3", "auroc")})
        except (KeyError, TypeError, ValueError) as e:
            sys.exit(f"error: {path}, line {line}: bad or missing field ({e})")
        if out[-1]["step"] <= 0:
            sys.exit(f"error: {path}, line {line}: step must be positive")
        # Fractions below 1: the power law takes log(1 - m), and percent would fit silently wrong.
        for k, _, _ in METRICS:
            if not 0.0 <= out[-1][k] < 1.0:
                sys.exit(f"error: {path}, line {line}: {k} = {out[-1][k]:g} is not a fraction in [0, 1)")
    return out


def fit_loglinear(t, m):
    b, a = np.polyfit(np.log2(t), m, 1)
    return a, b


def fit_power(t, m):
    """log(1 - m) = log c - k log t; returns (c, k)."""
    slope, icpt = np.polyfit(np.log(t), np.log(1.0 - m), 1)
    return math.exp(icpt), -slope


def steps_to(model, params, target):
    """The step at which the fitted curve reaches `target`, or inf when it never does."""
    if model == "loglinear":
        a, b = params
        return 2.0 ** ((target - a) / b) if b > 0 else math.inf
    c, k = params
    return (c / (1.0 - target)) ** (1.0 / k) if k > 0 else math.inf


def predict(model, params, t):
    t = np.asarray(t, dtype=float)
    if model == "loglinear":
        a, b = params
        return a + b * np.log2(t)
    c, k = params
    return 1.0 - c * t ** (-k)


FITS = {"loglinear": fit_loglinear, "power": fit_power}


def steps_text(n):
    return "never" if math.isinf(n) else f"{n:,.0f}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--csv", default="docs/heldout_by_step.csv")
    p.add_argument("--from-step", type=float, default=2000.0, help="first step the fit uses")
    p.add_argument("--plot", help="write the data, both fits and the targets to this PNG")
    a = p.parse_args()
    rows = read_rows(a.csv)
    used = [r for r in rows if r["step"] >= a.from_step]
    if len(used) < 3:
        sys.exit(f"error: {a.csv}: need at least 3 checkpoints from step {a.from_step:g}, found {len(used)}")
    t = np.array([r["step"] for r in used])
    last = t.max()
    print(f"{len(used)} held-out checkpoints from step {t.min():g} to {last:g} ({a.csv})")
    print(f"{'metric':<17}{'model':<11}{'now':>7}{'per doubling':>14}{'target':>8}"
          f"{'steps to target':>17}{'x now':>8}{'leave-one-out x':>18}")
    fitted = {}
    for key, name, target in METRICS:
        m = np.array([r[key] for r in used])
        for model, fit in FITS.items():
            params = fit(t, m)
            fitted[(key, model)] = params
            now = float(predict(model, params, last))
            gain = float(predict(model, params, 2 * last)) - now
            n = steps_to(model, params, target)
            loo = []
            for i in range(len(t)):
                keep = np.arange(len(t)) != i
                loo.append(steps_to(model, fit(t[keep], m[keep]), target) / last)
            lo, hi = min(loo), max(loo)
            spread = "never" if math.isinf(hi) and math.isinf(lo) else f"{lo:.1f}-{hi:.1f}"
            print(f"{name:<17}{model:<11}{now:>7.3f}{gain:>+14.3f}{target:>8.2f}{steps_text(n):>17}"
                  f"{'' if math.isinf(n) else f'{n / last:.1f}':>8}{spread:>18}")
    if a.plot:
        plot(a.plot, rows, fitted, a.from_step, last)


def plot(path, rows, fitted, from_step, last):
    try:
        import matplotlib
    except ImportError:
        sys.exit("error: --plot needs matplotlib: .venv/bin/python -m pip install matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.2))
    tt = np.geomspace(from_step, 200_000, 200)
    t_all = np.array([r["step"] for r in rows])
    for ax, (key, name, target) in zip(axes, METRICS):
        m_all = np.array([r[key] for r in rows])
        used = t_all >= from_step
        ax.plot(t_all[used], m_all[used], "o", color="k", label="held-out checkpoints (fitted)")
        ax.plot(t_all[~used], m_all[~used], "o", mfc="none", color="gray", label="before the fit's range")
        ax.plot(tt, predict("loglinear", fitted[(key, "loglinear")], tt), "-", color="tab:blue",
                label="log-linear fit")
        ax.plot(tt, predict("power", fitted[(key, "power")], tt), "--", color="tab:orange",
                label="power-law fit of the error")
        ax.axhline(target, color="tab:red", lw=1, label="target")
        ax.annotate(f"target {target:.2f}", (from_step, target), xytext=(2, 3),
                    textcoords="offset points", color="tab:red", fontsize=8)
        ax.axvline(last, color="gray", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("training steps (320x256, batch 1)")
        ax.set_title(f"held-out {name}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
