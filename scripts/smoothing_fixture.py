#!/usr/bin/env python3
"""Writes src/linalg/fixtures/smoothing_fixture.json: a SciPy reference for
crate::linalg::smoothing (the cubic smoothing spline).

Run from the crate root, in a venv with numpy and scipy >= 1.10:
    python3 -m venv .venv && .venv/bin/pip install numpy scipy
    .venv/bin/python scripts/smoothing_fixture.py

scipy.interpolate.make_smoothing_spline(x, y, w, lam) minimizes
    sum_i w_i (y_i - f(x_i))^2 + lam * integral f''(u)^2 du,
the same objective and the same lam as mantra, so fitted curves are compared at equal lam.
For every series the fixture stores:
  * at a fixed lam (with weights where the case has them): f, f', f'' at the data times and at
    points between them (and two outside the data, where the natural spline is linear);
  * the hat matrix's trace (effective degrees of freedom) and the GCV score at that lam,
    computed by brute force: column i of the hat matrix is the spline through the unit vector
    e_i (n dense fits), independent of any banded algorithm;
  * for unit-weight cases, scipy's own GCV choice (lam=None: bounded Brent on lam in (0, n))
    with its fitted values, and a dense reference minimizer of the brute-force GCV score
    n * sum w r^2 / (n - tr A)^2 (a fine grid in log lam, then bounded Brent in log lam around
    the grid's best point), which is what mantra's search should find.
"""
import json
import pathlib

import numpy as np
import scipy
from scipy.interpolate import make_smoothing_spline
from scipy.optimize import minimize_scalar

rng = np.random.default_rng(20261224)


def hat_matrix(x, w, lam):
    n = len(x)
    h = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        h[:, i] = make_smoothing_spline(x, e, w=w, lam=lam)(x)
    return h


def gcv_dense(x, y, w, lam):
    """Weighted GCV n * sum w r^2 / (n - tr A)^2 and tr A, by brute force."""
    n = len(x)
    ww = np.ones(n) if w is None else np.asarray(w)
    a = hat_matrix(x, w, lam)
    r = y - a @ y
    tr = np.trace(a)
    return n * np.sum(ww * r * r) / (n - tr) ** 2, tr


def dense_gcv_minimum(x, y):
    grid = np.linspace(-8, 4, 97)
    scores = [gcv_dense(x, y, None, 10.0**g)[0] for g in grid]
    i = int(np.argmin(scores))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(
        lambda g: gcv_dense(x, y, None, 10.0**g)[0],
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-7},
    )
    return 10.0**res.x


def between(x):
    """Points inside segments (at 0.3 of each of a few), and two outside the data."""
    k = np.arange(0, len(x) - 1, max(1, (len(x) - 1) // 9))
    inside = x[k] + 0.3 * (x[k + 1] - x[k])
    span = x[-1] - x[0]
    return np.concatenate([[x[0] - 0.1 * span], inside, [x[-1] + 0.05 * span]])


def case(name, x, y, w, lam, gcv):
    s = make_smoothing_spline(x, y, w=w, lam=lam)
    d1, d2 = s.derivative(1), s.derivative(2)
    xe = between(x)
    # Outside the data scipy's B-spline extrapolates the end cubic; the natural smoothing
    # spline is linear there: f(x0) + f'(x0)(x - x0), f'' = 0.
    def outside(t):
        end = x[0] if t < x[0] else x[-1]
        return s(end) + d1(end) * (t - end), float(d1(end)), 0.0

    ev = [outside(t) if (t < x[0] or t > x[-1]) else (s(t), d1(t), d2(t)) for t in xe]
    score, tr = gcv_dense(x, y, w, lam)
    out = {
        "name": name,
        "x": x.tolist(),
        "y": y.tolist(),
        "w": None if w is None else list(w),
        "lam": lam,
        "f": s(x).tolist(),
        "df": d1(x).tolist(),
        "ddf": d2(x).tolist(),
        "x_eval": xe.tolist(),
        "f_eval": [float(v[0]) for v in ev],
        "df_eval": [float(v[1]) for v in ev],
        "ddf_eval": [float(v[2]) for v in ev],
        "dof": tr,
        "gcv": score,
    }
    if gcv:
        lam_scipy, sg = scipy_gcv(x, y)
        ref = dense_gcv_minimum(x, y)
        score_ref, tr_ref = gcv_dense(x, y, None, ref)
        out["gcv_choice"] = {
            "scipy_lam": lam_scipy,
            "scipy_f": sg(x).tolist(),
            "dense_lam": ref,
            "dense_gcv": score_ref,
            "dense_dof": tr_ref,
        }
    return out


def scipy_gcv(x, y):
    """scipy's own GCV choice (lam=None) and its spline. make_smoothing_spline does not return
    the lam it chose, so the private helper that computes it is wrapped to record it."""
    from scipy.interpolate import _bsplines

    seen = []
    inner = _bsplines._compute_optimal_gcv_parameter

    def spy(*args):
        lam = inner(*args)
        seen.append(float(lam))
        return lam

    _bsplines._compute_optimal_gcv_parameter = spy
    try:
        s = make_smoothing_spline(x, y)
    finally:
        _bsplines._compute_optimal_gcv_parameter = inner
    assert len(seen) == 1
    return seen[0], s


cases = []

x = np.linspace(0.0, 10.0, 40)
y = np.sin(x) + 0.3 * np.cos(2.3 * x) + 0.1 * rng.standard_normal(40)
cases.append(case("uniform", x, y, None, 0.05, True))

x = np.sort(rng.uniform(0.0, 6.0, 60))
y = np.exp(-x / 3.0) * np.sin(2.0 * x) + 0.05 * rng.standard_normal(60)
cases.append(case("uneven", x, y, None, 0.002, True))
w = rng.uniform(0.5, 2.0, 60)
cases.append(case("uneven_weighted", x, y, w, 0.002, False))

x = np.sort(rng.uniform(-2.0, 3.0, 30))
y = 3.0 + x**3 - 2.0 * x + 0.4 * rng.standard_normal(30)
cases.append(case("cubic_trend", x, y, None, 0.1, True))

# 500 Hz, seconds: a tiny lam in these units (scale handling).
t = np.arange(200) / 500.0
y = 0.3 * np.sin(2 * np.pi * 0.7 * t) + 0.1 * np.cos(2 * np.pi * 1.9 * t) + 1e-3 * rng.standard_normal(200)
cases.append(case("rate_500hz", t, y, None, 2e-8, False))

out = {
    "scipy_version": scipy.__version__,
    "numpy_version": np.__version__,
    "cases": cases,
}
path = pathlib.Path("src/linalg/fixtures/smoothing_fixture.json")
path.parent.mkdir(parents=True, exist_ok=True)
path.write_text(json.dumps(out, indent=1) + "\n")
print(f"wrote {path}")
for c in cases:
    line = f"{c['name']}: n {len(c['x'])}, lam {c['lam']}, dof {c['dof']:.4f}, gcv {c['gcv']:.6g}"
    if "gcv_choice" in c:
        g = c["gcv_choice"]
        line += f"; scipy gcv lam {g['scipy_lam']:.6g}, dense lam {g['dense_lam']:.6g}"
    print(line)
