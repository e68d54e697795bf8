"""Fixture for mantra's constrained-alignment tests, solved independently with cvxpy.

Run (a venv with cvxpy and numpy; cvxpy ships HiGHS):
  python -m venv .venv && .venv/bin/pip install cvxpy numpy
  .venv/bin/python scripts/constrained_fixture.py   # writes src/align/fixtures/constrained_fixture.json

The reference problems are stated with *every* training-row constraint (no constraint
generation), the way a user would write them in cvxpy:
  standardize (ddof = 0) each side, PCA by eigh of the correlation matrix, latents
  S = Z_s V_s, T = Z_t V_t (J columns);
  bounded:        min (1/N)‖T − S Aᵀ‖²_F + λ‖A‖²_F
                  s.t. lo_c ≤ μ_c + σ_c (S Aᵀ V_tᵀ)[n, c] ≤ hi_c for every row n, bounded c;
  sparse:         min (1/N)‖T − S Aᵀ‖²_F + λ‖A‖²_F + ℓ Σ|A_ik|  (no bounds);
  rough-bounded:  min ‖A − A_r‖²_F, A_r = diag(sign_i sqrt(λ_t,i / λ_s,i)), sign_i =
                  sign(skew(S_i) · skew(T_i)), s.t. the bounds on the transferred source rows.
The reference solver is HiGHS's QP solver through cvxpy (independent of clarabel; CVXOPT
through cvxpy fails at tolerances tighter than its defaults); CLARABEL through cvxpy at
1e-11 tolerances is recorded beside it as a second opinion. Eigenvector
signs differ between numpy and the Rust code, so the fixture stores the sign-invariant
data-space map M = V_t A V_sᵀ and the objective value, never A itself.
"""

import json
import pathlib

import cvxpy as cp
import numpy as np

rng = np.random.default_rng(20261215)
n, ds, dt, r, j = 150, 4, 3, 3, 2
x = (rng.exponential(size=(n, r)) - 1.0) * np.array([3.0, 2.0, 1.0])
src = x @ rng.normal(size=(r, ds)) + rng.normal(size=ds) * 5 + 0.2 * rng.normal(size=(n, ds))
tgt = x @ rng.normal(size=(r, dt)) + rng.normal(size=dt) * 5 + 0.2 * rng.normal(size=(n, dt))
ridge, l1 = 0.01, 0.05


def pca(d):
    mu, sd = d.mean(0), d.std(0)
    z = (d - mu) / sd
    w, v = np.linalg.eigh(np.cov(z.T, ddof=0))
    order = np.argsort(w)[::-1]
    return mu, sd, z, w[order], v[:, order]


mu_s, sd_s, zs, lam_s, vs = pca(src)
mu_t, sd_t, zt, lam_t, vt = pca(tgt)
vs, vt = vs[:, :j], vt[:, :j]
s, t = zs @ vs, zt @ vt

# The unconstrained direct fit, to place active bounds.
a0 = np.linalg.solve(s.T @ s / n + ridge * np.eye(j), s.T @ t / n).T
free = mu_t + sd_t * (s @ a0.T @ vt.T)
lo_f, hi_f = free.min(0), free.max(0)
bounded = [0, 2]
bounds = [
    {"column": c, "lo": float(lo_f[c] + 0.2 * (hi_f[c] - lo_f[c])), "hi": float(hi_f[c] - 0.1 * (hi_f[c] - lo_f[c]))}
    for c in bounded
]


def bound_constraints(a, lat):
    y = lat @ a.T @ vt.T  # N × D_t, standardized
    cons = []
    for b in bounds:
        c = b["column"]
        cons += [mu_t[c] + sd_t[c] * y[:, c] >= b["lo"], mu_t[c] + sd_t[c] * y[:, c] <= b["hi"]]
    return cons


def solve(objective, cons, solver):
    prob = cp.Problem(cp.Minimize(objective), cons)
    if solver == "HIGHS":
        prob.solve(solver="HIGHS")
    else:
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert prob.status == cp.OPTIMAL, prob.status
    return prob.value


def direct_objective(a, l1w):
    return cp.sum_squares(t - s @ a.T) / n + ridge * cp.sum_squares(a) + l1w * cp.sum(cp.abs(a))


def skew(v):
    v = v - v.mean(0)
    return (v**3).mean(0) / (v**2).mean(0) ** 1.5


signs = np.where(skew(s) * skew(t) < 0, -1.0, 1.0)
a_r = np.diag(signs * np.sqrt(lam_t[:j] / lam_s[:j]))
free_r = mu_t + sd_t * (s @ a_r.T @ vt.T)
lo_r, hi_r = free_r.min(0), free_r.max(0)
rough_bounds = [
    {"column": c, "lo": float(lo_r[c] + 0.15 * (hi_r[c] - lo_r[c])), "hi": float(hi_r[c] - 0.15 * (hi_r[c] - lo_r[c]))}
    for c in bounded
]

results = {}
for solver in ["HIGHS", "CLARABEL"]:
    out = {}
    a = cp.Variable((j, j))
    obj = solve(direct_objective(a, 0.0), bound_constraints(a, s), solver)
    m = vt @ a.value @ vs.T
    out["bounded"] = {"objective": obj, "m": m.ravel().tolist(),
                      "transferred": (mu_t + sd_t * (s @ a.value.T @ vt.T)).ravel().tolist()}
    a = cp.Variable((j, j))
    obj = solve(direct_objective(a, l1), [], solver)
    out["sparse"] = {"objective": obj, "m": (vt @ a.value @ vs.T).ravel().tolist()}
    a = cp.Variable((j, j))
    saved = bounds
    bounds = rough_bounds
    obj = solve(cp.sum_squares(a - a_r), bound_constraints(a, s), solver)
    bounds = saved
    out["rough_bounded"] = {"objective": obj, "m": (vt @ a.value @ vs.T).ravel().tolist()}
    results[solver] = out

# Constant terms: the Rust objective is E‖t − A s‖² + λ‖A‖²_F (+ ℓ‖A‖₁) over the J latents,
# which is exactly the cvxpy objective above (both use 1/N and the same latents).
fixture = {
    "generator": f"scripts/constrained_fixture.py (cvxpy {cp.__version__}, numpy {np.__version__})",
    "rows": n, "source_cols": ds, "target_cols": dt, "latent_dim": j,
    "ridge": ridge, "l1": l1,
    "source": src.ravel().tolist(), "target": tgt.ravel().tolist(),
    "bounds": bounds, "rough_bounds": rough_bounds,
    "rough_signs_invariant": "sign(skew_s * skew_t)",
    "highs": results["HIGHS"], "clarabel_via_cvxpy": results["CLARABEL"],
}
out = pathlib.Path(__file__).resolve().parent.parent / "src/align/fixtures/constrained_fixture.json"
out.write_text(json.dumps(fixture, indent=1) + "\n")
for name in ["bounded", "sparse", "rough_bounded"]:
    a, b = results["HIGHS"][name], results["CLARABEL"][name]
    print(f"{name}: objective highs {a['objective']:.12g} clarabel {b['objective']:.12g}; "
          f"max |ΔM| {np.max(np.abs(np.array(a['m']) - np.array(b['m']))):.2e}")
print(f"wrote {out}")
