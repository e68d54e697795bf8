#!/usr/bin/env python3
"""Peers of examples/gp_bench.rs: training time and held-out nMSE on the same WAM-4 rows.

Usage: .venv/bin/python scripts/gp_bench_peers.py target/gp_bench_data.json
(the Rust example writes the file and calls this script itself; GP_BENCH_PYTHON picks the
interpreter). Needs numpy and scikit-learn; GPy is optional (skipped with a note if missing):
    python3 -m venv .venv && .venv/bin/pip install numpy scikit-learn GPy

Inputs/outputs are standardized as in crate::gp (population std, ddof=0); all three outputs
share one kernel, as in mantra. Models:
* scikit-learn GaussianProcessRegressor, fixed kernel (mantra's fitted hyperparameters,
  optimizer=None) on the same first n_exact rows as mantra's exact GP;
* scikit-learn GPR with its own L-BFGS-B fit (2 starts) on 600 seeded random training rows
  (mantra's hyperparameter fit also uses 600 subsampled rows);
* GPy SparseGPRegression (variational/DTC with M inducing points, seeded random subset of
  the training rows), M = 50, 100, 200, on all training rows: (a) mantra's hyperparameters
  and the inducing inputs fixed, (b) everything optimized (L-BFGS-B, max 50 iterations,
  starting from (a)).
"""
import json
import sys
import time
import warnings

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

warnings.filterwarnings("ignore", category=ConvergenceWarning)

d = json.load(open(sys.argv[1]))
n_in, n_out = d["n_in"], d["n_out"]
x = np.array(d["x_train"]).reshape(-1, n_in)
y = np.array(d["y_train"]).reshape(-1, n_out)
xt = np.array(d["x_test"]).reshape(-1, n_in)
yt = np.array(d["y_test"]).reshape(-1, n_out)
n_exact = int(d.get("n_exact", 2000))
mx, sx = x.mean(0), x.std(0)
my, sy = y.mean(0), y.std(0)
zx, zy, zt = (x - mx) / sx, (y - my) / sy, (xt - mx) / sx
sf2, ls, sn2 = d["signal_var"], np.array(d["length_scales"]), d["noise_var"]


def nmse(pred_std):
    pred = my + sy * pred_std
    return float(np.mean(((pred - yt) ** 2).mean(0) / yt.var(0)))


def row(label, train_s, score, extra=""):
    print(f"{label:<58} train {train_s:8.3f} s   nMSE {score:.2e} {extra}")


def sklearn_run(rows, kernel, optimizer, label, restarts=0):
    gpr = GaussianProcessRegressor(
        kernel=kernel, optimizer=optimizer, n_restarts_optimizer=restarts, alpha=0.0, random_state=0
    )
    t = time.perf_counter()
    gpr.fit(zx[rows], zy[rows])
    fit_s = time.perf_counter() - t
    row(label, fit_s, nmse(gpr.predict(zt)))
    return gpr


fixed = ConstantKernel(sf2, "fixed") * RBF(ls, "fixed") + WhiteKernel(sn2, "fixed")
sklearn_run(slice(0, n_exact), fixed, None, f"sklearn GPR, fixed kernel, first {n_exact} rows")
free = ConstantKernel(1.0) * RBF([1.0] * n_in) + WhiteKernel(0.01, (1e-6, 10.0))
sub = np.sort(np.random.default_rng(1).choice(len(zx), size=600, replace=False))
g = sklearn_run(sub, free, "fmin_l_bfgs_b", "sklearn GPR, own L-BFGS-B fit (2 starts), 600 random rows", 1)
print(f"  sklearn fitted kernel: {g.kernel_}")

try:
    import GPy
except Exception as e:  # noqa: BLE001 - report any import failure
    print(f"GPy not available ({type(e).__name__}: {e}); SparseGPRegression skipped")
    sys.exit(0)

rng = np.random.default_rng(0)
for m in (50, 100, 200):
    z0 = zx[rng.choice(len(zx), size=m, replace=False)]
    kern = GPy.kern.RBF(n_in, variance=sf2, lengthscale=ls.copy(), ARD=True)
    t = time.perf_counter()
    sp = GPy.models.SparseGPRegression(zx, zy, kernel=kern, Z=z0.copy())
    sp.likelihood.variance = max(sn2, 1e-6)
    fit_s = time.perf_counter() - t
    mean, _ = sp.predict(zt)
    row(f"GPy SparseGPRegression M={m}, fixed hyp. and Z, all rows", fit_s, nmse(mean))
    t = time.perf_counter()
    sp.likelihood.variance.constrain_bounded(1e-6, 10.0, warning=False)
    with np.errstate(all="ignore"):
        sp.optimize(messages=False, max_iters=50)
    fit_s += time.perf_counter() - t
    mean, _ = sp.predict(zt)
    row(f"GPy SparseGPRegression M={m}, optimized (≤50 it.)", fit_s, nmse(mean))
print(f"(GPy {GPy.__version__}, numpy {np.__version__})")
