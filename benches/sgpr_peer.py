#!/usr/bin/env python3
"""The peer of examples/sarcos_bench.rs: GPyTorch's SGPR (Titsias' collapsed bound, the
`InducingPointKernel` model) on the same rows, run by the benchmark with
`$SARCOS_PEER_PYTHON benches/sgpr_peer.py target/sarcos`.

Not part of CI. Its own venv: `python3 -m venv V && V/bin/pip install numpy torch gpytorch`
(torch's wheel from PyPI). With torch 2.16 and gpytorch 1.15.2 (linear_operator 0.6.1),
importing gpytorch fails on `torch.jit.script`, which that torch no longer has; the shim below
makes it the identity (TorchScript only compiles two helper functions of the conjugate-
gradient solver, which SGPR's Cholesky path does not use).

What it does, as GPyTorch's SGPR tutorial does: inputs and outputs standardized (mean and
population standard deviation, as mantra), one model per torque (GPyTorch's SGPR has no
shared-kernel multi-output form; mantra's sgpr fits the 7 torques with one kernel), a
ScaleKernel(RBFKernel(ard_num_dims=21)) with M inducing points started at M seeded random
training rows, Adam with learning rate 0.1 for `SGPR_PEER_ITERS` (default 50) steps on the
exact marginal likelihood of the model (the collapsed bound), in float64 on 2 threads.
Prints one table row per M in `SGPR_PEER_M` (default 250,500): total training time over the
7 torques, per-joint SMSE on the test rows, and the p99 of one-row predictions with variance
(all 7 models per row) over the first 200 test rows.
"""
import os
import sys
import time

import numpy as np
import torch

if not hasattr(torch.jit, "script"):
    torch.jit.script = lambda fn=None, *a, **k: fn
import gpytorch  # noqa: E402

torch.set_num_threads(2)
# One-row predictions timed (all 7 models per row): GPyTorch's single-row predict takes
# milliseconds, so 200 rows rather than mantra's 2 000.
LATENCY_ROWS = 200
torch.set_default_dtype(torch.float64)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def load(path):
    data = np.loadtxt(path, delimiter=",")
    return data[:, :21], data[:, 21:]


class Sgpr(gpytorch.models.ExactGP):
    def __init__(self, x, y, z, likelihood):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean()
        base = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))
        self.covar_module = gpytorch.kernels.InducingPointKernel(
            base, inducing_points=z.clone(), likelihood=likelihood
        )

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def main():
    folder = sys.argv[1] if len(sys.argv) > 1 else "target/sarcos"
    t0 = time.perf_counter()
    x, y = load(os.path.join(folder, "train.csv"))
    tx, ty = load(os.path.join(folder, "test.csv"))
    log(f"loaded {len(x)} + {len(tx)} rows in {time.perf_counter() - t0:.1f} s")
    mx, sx = x.mean(0), x.std(0)
    my, sy = y.mean(0), y.std(0)
    X = torch.tensor((x - mx) / sx)
    TX = torch.tensor((tx - mx) / sx)
    Y = (y - my) / sy
    iters = int(os.environ.get("SGPR_PEER_ITERS", "50"))
    for m in [int(v) for v in os.environ.get("SGPR_PEER_M", "250,500").split(",")]:
        rng = np.random.default_rng(0)
        z = X[rng.choice(len(X), m, replace=False)]
        models = []
        start = time.perf_counter()
        for j in range(7):
            yj = torch.tensor(Y[:, j])
            lik = gpytorch.likelihoods.GaussianLikelihood()
            model = Sgpr(X, yj, z, lik)
            model.train()
            lik.train()
            opt = torch.optim.Adam(model.parameters(), lr=0.1)
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
            for _ in range(iters):
                opt.zero_grad()
                loss = -mll(model(X), yj)
                loss.backward()
                opt.step()
            model.eval()
            lik.eval()
            models.append(model)
            log(f"M={m}: torque {j + 1} trained, {time.perf_counter() - start:.1f} s so far")
        train_s = time.perf_counter() - start
        t0 = time.perf_counter()
        smse = []
        with torch.no_grad():
            for j, model in enumerate(models):
                mean = model(TX).mean.numpy() * sy[j] + my[j]
                smse.append(np.mean((mean - ty[:, j]) ** 2) / np.var(ty[:, j]))
            log(f"M={m}: test predictions in {time.perf_counter() - t0:.1f} s")
            lat = []
            for r in range(LATENCY_ROWS):
                row = TX[r : r + 1]
                t = time.perf_counter()
                for model in models:
                    out = model(row)
                    _ = (out.mean, out.variance)
                lat.append((time.perf_counter() - t) * 1e6)
        p99 = float(np.percentile(lat, 99))
        joints = " ".join(f"{v:.4f}" for v in smse)
        print(
            f"| gpytorch M={m:<5} | {train_s:>8.1f} | {np.mean(smse):.4f} | {joints} | {p99:>7.1f} |"
            f" Adam {iters} steps x 7 torques, torch {torch.__version__}, gpytorch {gpytorch.__version__} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
