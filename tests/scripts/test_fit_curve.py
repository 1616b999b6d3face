#!/usr/bin/env python3
"""Known answers for scripts/fit_curve.py: both models recover exact curves and the steps at which
they reach a target, and a bad CSV is refused with its file and line named."""
import math
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
import fit_curve  # noqa: E402

t = np.array([1000.0, 2000.0, 3000.0, 5000.0, 8000.0])

# m = 0.3 + 0.05 log2 t reaches 0.8 at t = 2^10.
a, b = fit_curve.fit_loglinear(t, 0.3 + 0.05 * np.log2(t))
assert abs(a - 0.3) < 1e-9 and abs(b - 0.05) < 1e-12, (a, b)
n = fit_curve.steps_to("loglinear", (a, b), 0.8)
assert abs(n - 1024.0) < 1e-6, n

# 1 - m = 0.5 t^-0.2 reaches 0.9 (error 0.1) at t = 5^5.
c, k = fit_curve.fit_power(t, 1.0 - 0.5 * t ** -0.2)
assert abs(c - 0.5) < 1e-9 and abs(k - 0.2) < 1e-12, (c, k)
n = fit_curve.steps_to("power", (c, k), 0.9)
assert abs(n - 3125.0) < 1e-6, n
assert np.allclose(fit_curve.predict("power", (c, k), t), 1.0 - 0.5 * t ** -0.2)

# A curve that does not rise never reaches its target.
assert math.isinf(fit_curve.steps_to("loglinear", (0.5, -0.01), 0.9))

HEADER = "step,weights,l1,less1,less3,auroc\n"


def run_cli(folder, name, body, *args):
    """Writes HEADER + body to folder/name and runs the script on it."""
    path = os.path.join(folder, name)
    with open(path, "w") as f:
        f.write(HEADER + body)
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts/fit_curve.py"), "--csv", path, *args],
                          capture_output=True, text=True)


with tempfile.TemporaryDirectory() as d:
    curve = "".join(f"{s:g},w,1.0,{m},{m},{m}\n" for s in t for m in [0.3 + 0.05 * math.log2(s)])
    r = run_cli(d, "good.csv", curve, "--from-step", "1000")
    assert r.returncode == 0, r.stderr
    # The targets 0.85 and 0.90 on m = 0.3 + 0.05 log2 t: t = 2^11 and 2^12.
    assert "2,048" in r.stdout and "4,096" in r.stdout, r.stdout
    r = run_cli(d, "bad.csv", "2000,w,1.0,0.5,0.6,0.8\n3000,w,1.0,oops,0.6,0.8\n")
    assert r.returncode != 0 and "bad.csv, line 3" in r.stderr, (r.returncode, r.stderr)
    # Percent instead of fractions is refused, not fitted (log(1 - m) of a negative number).
    r = run_cli(d, "pct.csv", "2000,w,1.0,52.2,66.6,0.81\n")
    assert r.returncode != 0 and "pct.csv, line 2: less1 = 52.2" in r.stderr, (r.returncode, r.stderr)
print("fit_curve: ok")
