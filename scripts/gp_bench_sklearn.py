#!/usr/bin/env python3
"""scikit-learn side of examples/gp_bench.rs: GPR training time and held-out nMSE on the same data.

Usage: .venv/bin/python scripts/gp_bench_sklearn.py target/gp_bench_data.json
(the Rust example writes the file and calls this script itself).
Inputs/outputs are standardized as in crate::gp (population std).
"""
import json
import sys
import time
import warnings

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

warnings.filterwarnings("ignore", category=ConvergenceWarning)

d = json.load(open(sys.argv[1]))
n_in, n_out = d["n_in"], d["n_out"]
x = np.array(d["x_train"]).reshape(-1, n_in)
y = np.array(d["y_train"]).reshape(-1, n_out)
xt = np.array(d["x_test"]).reshape(-1, n_in)
yt = np.array(d["y_test"]).reshape(-1, n_out)
mx, sx = x.mean(0), x.std(0)
my, sy = y.mean(0), y.std(0)


def nmse(pred):
    return float(np.mean(((pred - yt) ** 2).mean(0) / yt.var(0)))


def run(n, kernel, optimizer, label, restarts=0):
    zx, zy = (x[:n] - mx) / sx, (y[:n] - my) / sy
    gpr = GaussianProcessRegressor(
        kernel=kernel, optimizer=optimizer, n_restarts_optimizer=restarts, alpha=0.0, random_state=0
    )
    t = time.perf_counter()
    gpr.fit(zx, zy)
    fit_s = time.perf_counter() - t
    t = time.perf_counter()
    m = gpr.predict((xt - mx) / sx)
    pred_s = time.perf_counter() - t
    print(
        f"sklearn {label}: n={n} fit {fit_s:.2f} s, predict {len(xt) / pred_s:.0f} rows/s, "
        f"nMSE {nmse(my + sy * m):.2e}"
    )
    return gpr


fixed = ConstantKernel(d["signal_var"], "fixed") * RBF(d["length_scales"], "fixed") + WhiteKernel(
    d["noise_var"], "fixed"
)
run(2000, fixed, None, "fixed kernel (mantra's hyperparameters)")
free = ConstantKernel(1.0) * RBF([1.0] * n_in) + WhiteKernel(0.01, (1e-6, 10.0))
g = run(1000, free, "fmin_l_bfgs_b", "fitted kernel (L-BFGS-B, 2 starts)", restarts=1)
print(f"sklearn fitted kernel: {g.kernel_}")
