"""Times numpy / scikit-learn (and POT if installed) on the data written by
`cargo run --release --example align_bench` (/tmp/align_bench_{source,target}.f64).

direct: StandardScaler + PCA(J) on each side + least squares on the latents.
numpy_cov_direct: the Rust core's math in plain numpy (np.cov of the joint data, eigh, solve).
rough: StandardScaler + PCA(J) on each side + diagonal sqrt(lambda_t/lambda_s) (positive signs).
transfer: the direct transfer of all source rows only.
POT: ot.da.LinearGWTransport fit + transform on the raw data (different method; timing only).
Prints one JSON object (best of 3).
"""

import json
import time

import numpy as np
from sklearn.decomposition import PCA
from sklearn.preprocessing import StandardScaler

N, DS, DT, J = 200_000, 32, 28, 18
src = np.fromfile("/tmp/align_bench_source.f64", dtype="<f8").reshape(N, DS)
tgt = np.fromfile("/tmp/align_bench_target.f64", dtype="<f8").reshape(N, DT)


def best_of(f, reps=3):
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def fit_direct():
    sc_s, sc_t = StandardScaler().fit(src), StandardScaler().fit(tgt)
    zs, zt = sc_s.transform(src), sc_t.transform(tgt)
    p_s, p_t = PCA(J, svd_solver="full").fit(zs), PCA(J, svd_solver="full").fit(zt)
    s, t = p_s.transform(zs), p_t.transform(zt)
    a, *_ = np.linalg.lstsq(s, t, rcond=None)  # t ≈ s a
    return sc_s, sc_t, p_s, p_t, a


def fit_rough():
    sc_s, sc_t = StandardScaler().fit(src), StandardScaler().fit(tgt)
    p_s = PCA(J, svd_solver="full").fit(sc_s.transform(src))
    p_t = PCA(J, svd_solver="full").fit(sc_t.transform(tgt))
    return np.sqrt(p_t.explained_variance_ / p_s.explained_variance_)


def fit_direct_numpy_cov():
    """Same math as the Rust core (moments -> correlation -> eigh -> latent solve), in numpy."""
    x = np.hstack([src, tgt])
    mu, sd = x.mean(0), x.std(0)
    c = np.cov(x, rowvar=False, ddof=0) / np.outer(sd, sd)
    ls, vs = np.linalg.eigh(c[:DS, :DS])
    lt, vt = np.linalg.eigh(c[DS:, DS:])
    vs, vt = vs[:, ::-1][:, :J], vt[:, ::-1][:, :J]
    s_ss = vs.T @ c[:DS, :DS] @ vs
    s_ts = vt.T @ c[DS:, :DS] @ vs
    return np.linalg.solve(s_ss, s_ts.T).T


def transfer(m):
    sc_s, sc_t, p_s, p_t, a = m
    return sc_t.inverse_transform(p_t.inverse_transform(p_s.transform(sc_s.transform(src)) @ a))


t_direct, model = best_of(fit_direct)
t_rough, _ = best_of(fit_rough)
t_cov, _ = best_of(fit_direct_numpy_cov)
t_transfer, out = best_of(lambda: transfer(model))
res = {
    "numpy": np.__version__,
    "direct_fit_s": round(t_direct, 4),
    "rough_fit_s": round(t_rough, 4),
    "numpy_cov_direct_fit_s": round(t_cov, 4),
    "transfer_s": round(t_transfer, 4),
    "checksum": float(out.sum()),
}
try:
    import ot

    def pot():
        m = ot.da.LinearGWTransport()
        m.fit(Xs=src, Xt=tgt)
        return m.transform(Xs=src)

    res["pot"] = ot.__version__
    res["pot_linear_gw_fit_transform_s"] = round(best_of(pot)[0], 4)
except Exception as e:  # POT missing or failing: report, do not fail
    res["pot_error"] = repr(e)
print(json.dumps(res))
