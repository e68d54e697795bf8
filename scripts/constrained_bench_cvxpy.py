"""cvxpy peer of examples/constrained_bench.rs: the same bounded-alignment problems.

Run by the example (MANTRA_BENCH_PYTHON=.../python cargo run --release --example
constrained_bench), or alone on its output:
  python scripts/constrained_bench_cvxpy.py target/constrained_bench/problems.json

For each problem (data and bounds written by the Rust example) it rebuilds the latents with
numpy (standardize with ddof = 0, eigh of the correlation matrix, J components) and solves

  min (1/N)‖T − S Aᵀ‖²_F  s.t.  lo_c ≤ μ_c + σ_c (S Aᵀ V_tᵀ)[n, c] ≤ hi_c

with the objective written from the latent moments (‖A L‖²_F − 2⟨A, Σ_ts⟩ + tr Σ_tt,
Σ_ss = L Lᵀ), as mantra does; written as a sum over the N rows instead, cvxpy adds N·J
auxiliary variables and is ~5x slower at J = 7 (measured once: 16.6 s against the figures
printed here)
two ways with cvxpy + CLARABEL:
  * generated: mantra's constraint-generation rule (each column's extremes under the
    unconstrained A, then the 8 worst violators per column and side per round, bounds
    tightened by τ/2 of the range, until no training row violates by more than τ);
  * full: every row, column and side at once (skipped when it would exceed 5e7 nonzeros).
Times are wall-clock of the whole solve (cvxpy's canonicalization included) and the solver's
own time. Objectives are compared with mantra's (the same function of A).
"""

import json
import pathlib
import sys
import time

import cvxpy as cp
import numpy as np

MAX_FULL_NNZ = 5e7


def load(spec, base):
    n, ds, dt = spec["rows"], spec["source_cols"], spec["target_cols"]
    s = np.fromfile(base / f"{spec['name']}_source.f64", dtype="<f8").reshape(n, ds)
    t = np.fromfile(base / f"{spec['name']}_target.f64", dtype="<f8").reshape(n, dt)
    return s, t


def pca(d, j):
    mu, sd = d.mean(0), d.std(0)
    z = (d - mu) / sd
    w, v = np.linalg.eigh(np.cov(z.T, ddof=0))
    v = v[:, np.argsort(w)[::-1]][:, :j]
    return mu, sd, z @ v, v


def objective(a, s, t):
    return float(np.mean(np.sum((t - s @ a.T) ** 2, axis=1)))


def moment_objective(a, s, t):
    """(1/N)‖T − S Aᵀ‖²_F from the moments, as mantra states it: J² terms, not N·J."""
    n = s.shape[0]
    css, cts, ctt = s.T @ s / n, t.T @ s / n, np.trace(t.T @ t) / n
    root = np.linalg.cholesky(css)  # css = root rootᵀ
    return cp.sum_squares(a @ root) - 2 * cp.sum(cp.multiply(a, cts)) + ctt


def solve_rows(s, t, vt, mu, sd, rows, lo, hi, tau):
    """rows: list of (row, column, upper) constraints; returns (A, solver s, wall s)."""
    j = s.shape[1]
    a = cp.Variable((j, j))
    cons = []
    if rows:
        idx = np.array([r for r, _, _ in rows])
        col = np.array([c for _, c, _ in rows])
        up = np.array([u for _, _, u in rows])
        # y_k = (V_t[c_k] A s_k) for each constrained (row, column).
        coef = np.einsum("ki,kl->kil", vt[col], s[idx]).reshape(len(rows), j * j)
        y = coef @ cp.vec(a.T, order="F")  # vec of A row-major
        rng = hi[col] - lo[col]
        h_up = (hi[col] - mu[col]) / sd[col] - 0.5 * tau * rng / sd[col]
        h_lo = (mu[col] - lo[col]) / sd[col] - 0.5 * tau * rng / sd[col]
        sign = np.where(up, 1.0, -1.0)
        cons = [cp.multiply(sign, y) <= np.where(up, h_up, h_lo)]
    prob = cp.Problem(cp.Minimize(moment_objective(a, s, t)), cons)
    start = time.perf_counter()
    prob.solve(solver="CLARABEL")
    wall = time.perf_counter() - start
    assert prob.status == cp.OPTIMAL, prob.status
    return a.value, prob.solver_stats.solve_time or 0.0, wall


def violations(a, s, vt, mu, sd, lo, hi):
    d = mu + sd * (s @ a.T @ vt.T)
    return np.maximum(np.maximum(lo - d, d - hi), 0.0) / (hi - lo), d


def generated(s, t, vt, mu, sd, lo, hi, tau, k, a0):
    _, d0 = violations(a0, s, vt, mu, sd, lo, hi)
    rows = [(int(np.argmax(d0[:, c])), c, True) for c in range(len(lo))]
    rows += [(int(np.argmin(d0[:, c])), c, False) for c in range(len(lo))]
    present = set(rows)
    solver_s = wall_s = 0.0
    for rounds in range(1, 51):
        a, sv, w = solve_rows(s, t, vt, mu, sd, rows, lo, hi, tau)
        solver_s, wall_s = solver_s + sv, wall_s + w
        v, d = violations(a, s, vt, mu, sd, lo, hi)
        if v.max() <= tau:
            return a, len(rows), rounds, solver_s, wall_s, v.max()
        for c in range(len(lo)):
            for upper in (True, False):
                side = (d[:, c] > hi[c]) if upper else (d[:, c] < lo[c])
                cand = np.where(side & (v[:, c] > tau))[0]
                worst = cand[np.argsort(-v[cand, c])][:k]
                for r in worst:
                    if (int(r), c, upper) not in present:
                        present.add((int(r), c, upper))
                        rows.append((int(r), c, upper))
    raise RuntimeError("did not converge in 50 rounds")


def full(s, t, vt, mu, sd, lo, hi):
    j = s.shape[1]
    a = cp.Variable((j, j))
    y = mu + cp.multiply(sd, s @ a.T @ vt.T)
    prob = cp.Problem(cp.Minimize(moment_objective(a, s, t)), [y >= lo, y <= hi])
    start = time.perf_counter()
    prob.solve(solver="CLARABEL")
    wall = time.perf_counter() - start
    assert prob.status == cp.OPTIMAL, prob.status
    return a.value, prob.solver_stats.solve_time or 0.0, wall


def main():
    spec_path = pathlib.Path(sys.argv[1])
    problems = json.loads(spec_path.read_text())
    print(f"cvxpy {cp.__version__} + CLARABEL, numpy {np.__version__}")
    print(f"{'J':>3} {'how':>9} {'bound':>8} {'rounds':>6} {'solver_ms':>10} {'wall_ms':>9} "
          f"{'max_viol':>9} {'objective':>14} {'rel_diff_vs_mantra':>19}")
    for p in problems:
        s_raw, t_raw = load(p, spec_path.parent)
        j, dt = p["latent_dim"], p["target_cols"]
        _, _, s, _ = pca(s_raw, j)
        mu, sd, t, vt = pca(t_raw, j)
        lo = np.full(dt, -np.inf)
        hi = np.full(dt, np.inf)
        for b in p["bounds"]:
            lo[b["column"]], hi[b["column"]] = b["lo"], b["hi"]
        a0 = np.linalg.solve(s.T @ s, s.T @ t).T
        ref = p["mantra"]["objective"]
        a, ncons, rounds, sv, w, mv = generated(s, t, vt, mu, sd, lo, hi, p["tolerance"],
                                                p["add_per_round"], a0)
        obj = objective(a, s, t)
        print(f"{j:>3} {'generated':>9} {ncons:>8} {rounds:>6} {sv * 1e3:>10.1f} {w * 1e3:>9.1f} "
              f"{mv:>9.1e} {obj:>14.10f} {abs(obj - ref) / abs(ref):>19.1e}")
        nnz = p["rows"] * dt * j * j
        if nnz > MAX_FULL_NNZ:
            print(f"{j:>3} {'full':>9} {2 * p['rows'] * dt:>8} skipped: {nnz:.1e} nonzeros "
                  f"(> {MAX_FULL_NNZ:.0e})")
            continue
        a, sv, w = full(s, t, vt, mu, sd, lo, hi)
        v, _ = violations(a, s, vt, mu, sd, lo, hi)
        obj = objective(a, s, t)
        print(f"{j:>3} {'full':>9} {2 * p['rows'] * dt:>8} {1:>6} {sv * 1e3:>10.1f} {w * 1e3:>9.1f} "
              f"{v.max():>9.1e} {obj:>14.10f} {abs(obj - ref) / abs(ref):>19.1e}")
    print("mantra (the rows above): " + "; ".join(
        f"J={p['latent_dim']}: {p['mantra']['constraints']} bound rows, {p['mantra']['rounds']} rounds, "
        f"solver {p['mantra']['solve_ms']:.1f} ms, total {p['mantra']['total_ms']:.1f} ms"
        for p in problems))


if __name__ == "__main__":
    main()
