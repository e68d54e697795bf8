#!/usr/bin/env python3
"""Writes src/gp/fixtures/sklearn_gpr.json: a scikit-learn reference for crate::gp.

Run from the crate root:  .venv/bin/python scripts/gp_fixture.py

Data: 60 train rows x 4 inputs x 3 outputs, 20 test rows (seeded numpy Generator). Inputs and
outputs are standardized here exactly as the Rust models do it (population std, ddof=0), and a
GaussianProcessRegressor with the fixed kernel
    ConstantKernel(signal_var) * RBF(length_scale=[...]) + WhiteKernel(noise_var)
(optimizer=None, alpha=0, normalize_y=False) is fitted on the standardized data. The fixture
stores raw data, the kernel, and the predictions mapped back to raw units:
mean, variance including the white noise (sklearn's return_std) and latent variance (minus noise).
"""
import json
import pathlib

import numpy as np
import sklearn
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

SIGNAL_VAR = 1.3
LENGTH_SCALES = [0.9, 1.4, 2.2, 3.0]
NOISE_VAR = 0.02

rng = np.random.default_rng(20261214)
n_train, n_test, d = 60, 20, 4
x_train = rng.uniform(-2.0, 2.0, size=(n_train, d)) * np.array([1.0, 0.5, 3.0, 1.5]) + np.array(
    [0.3, -1.0, 2.0, 0.0]
)
x_test = rng.uniform(-2.0, 2.0, size=(n_test, d)) * np.array([1.0, 0.5, 3.0, 1.5]) + np.array(
    [0.3, -1.0, 2.0, 0.0]
)


def f(x):
    return np.stack(
        [
            np.sin(x[:, 0]) + 0.5 * x[:, 1] ** 2,
            np.cos(0.5 * x[:, 2]) * x[:, 3],
            0.2 * x[:, 0] * x[:, 2] + 3.0,
        ],
        axis=1,
    ) * np.array([1.0, 10.0, 0.1])


y_train = f(x_train) + 0.05 * rng.standard_normal((n_train, 3))

mx, sx = x_train.mean(0), x_train.std(0)
my, sy = y_train.mean(0), y_train.std(0)
zx, zt, zy = (x_train - mx) / sx, (x_test - mx) / sx, (y_train - my) / sy

kernel = ConstantKernel(SIGNAL_VAR, "fixed") * RBF(LENGTH_SCALES, "fixed") + WhiteKernel(
    NOISE_VAR, "fixed"
)
gpr = GaussianProcessRegressor(kernel=kernel, optimizer=None, alpha=0.0, normalize_y=False)
gpr.fit(zx, zy)
mean_std, std_std = gpr.predict(zt, return_std=True)
var_noise_std = std_std**2  # includes WhiteKernel's diag
if var_noise_std.ndim == 1:
    var_noise_std = np.repeat(var_noise_std[:, None], 3, axis=1)
mean = my + sy * mean_std
var_with_noise = var_noise_std * sy**2
var_latent = (var_noise_std - NOISE_VAR) * sy**2

out = {
    "sklearn_version": sklearn.__version__,
    "n_in": d,
    "n_out": 3,
    "signal_var": SIGNAL_VAR,
    "length_scales": LENGTH_SCALES,
    "noise_var": NOISE_VAR,
    "x_train": x_train.ravel().tolist(),
    "y_train": y_train.ravel().tolist(),
    "x_test": x_test.ravel().tolist(),
    "mean": mean.ravel().tolist(),
    "var_with_noise": var_with_noise.ravel().tolist(),
    "var_latent": var_latent.ravel().tolist(),
    # Summed over the 3 outputs, on the standardized outputs.
    "log_marginal_likelihood_std": float(gpr.log_marginal_likelihood_value_),
}
path = pathlib.Path(__file__).resolve().parent.parent / "src/gp/fixtures/sklearn_gpr.json"
path.parent.mkdir(parents=True, exist_ok=True)
path.write_text(json.dumps(out, indent=1) + "\n")
print(f"wrote {path} (sklearn {sklearn.__version__})")
