"""Times numpy / scikit-learn (and POT if installed) on the data written by
`cargo run --release --example align_bench` (/tmp/align_bench_{source,target}.f64).

direct: StandardScaler + PCA(J) on each side + least squares on the latents.
numpy_cov_direct: the Rust core's math in plain numpy (np.cov of the joint data, eigh, solve).
rough: StandardScaler + PCA(J) on each side + diagonal sqrt(lambda_t/lambda_s) (positive signs).
transfer: the direct transfer of all source rows only.
POT: ot.da.LinearGWTransport fit + transform on the raw data (different method; timing only).
Prints one JSON object (best of 3). If /tmp/align_bench_rust.json (written by the example) is
there, a second JSON object gives the ratios of that run: peer time / mantra time, and mantra's
time over its floors (the faer XtX pass and the memory copy of the same run).

`numpy_peer(src, tgt, j)` is also the in-memory peer of `benches/align_service.py`.
"""

import json
import time

import numpy as np
from sklearn.decomposition import PCA
from sklearn.preprocessing import StandardScaler

N, DS, DT, J = 200_000, 32, 28, 18


def best_of(f, reps=3):
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def fit_direct(src, tgt, j):
    sc_s, sc_t = StandardScaler().fit(src), StandardScaler().fit(tgt)
    zs, zt = sc_s.transform(src), sc_t.transform(tgt)
    p_s, p_t = PCA(j, svd_solver="full").fit(zs), PCA(j, svd_solver="full").fit(zt)
    s, t = p_s.transform(zs), p_t.transform(zt)
    a, *_ = np.linalg.lstsq(s, t, rcond=None)  # t ≈ s a
    return sc_s, sc_t, p_s, p_t, a


def fit_rough(src, tgt, j):
    sc_s, sc_t = StandardScaler().fit(src), StandardScaler().fit(tgt)
    p_s = PCA(j, svd_solver="full").fit(sc_s.transform(src))
    p_t = PCA(j, svd_solver="full").fit(sc_t.transform(tgt))
    return np.sqrt(p_t.explained_variance_ / p_s.explained_variance_)


def fit_direct_numpy_cov(src, tgt, j):
    """Same math as the Rust core (moments -> correlation -> eigh -> latent solve), in numpy."""
    ds = src.shape[1]
    x = np.hstack([src, tgt])
    mu, sd = x.mean(0), x.std(0)
    c = np.cov(x, rowvar=False, ddof=0) / np.outer(sd, sd)
    ls, vs = np.linalg.eigh(c[:ds, :ds])
    lt, vt = np.linalg.eigh(c[ds:, ds:])
    vs, vt = vs[:, ::-1][:, :j], vt[:, ::-1][:, :j]
    s_ss = vs.T @ c[:ds, :ds] @ vs
    s_ts = vt.T @ c[ds:, :ds] @ vs
    return np.linalg.solve(s_ss, s_ts.T).T


def transfer(src, m):
    sc_s, sc_t, p_s, p_t, a = m
    return sc_t.inverse_transform(p_t.inverse_transform(p_s.transform(sc_s.transform(src)) @ a))


def numpy_peer(src, tgt, j):
    """Best-of-3 seconds of the numpy pipelines: direct fit, rough fit, transfer (and its output)."""
    t_direct, model = best_of(lambda: fit_direct(src, tgt, j))
    t_rough, _ = best_of(lambda: fit_rough(src, tgt, j))
    t_transfer, out = best_of(lambda: transfer(src, model))
    return {"direct_fit_s": t_direct, "rough_fit_s": t_rough, "transfer_s": t_transfer}, out


def main():
    src = np.fromfile("/tmp/align_bench_source.f64", dtype="<f8").reshape(N, DS)
    tgt = np.fromfile("/tmp/align_bench_target.f64", dtype="<f8").reshape(N, DT)
    peer, out = numpy_peer(src, tgt, J)
    t_direct, t_rough, t_transfer = peer["direct_fit_s"], peer["rough_fit_s"], peer["transfer_s"]
    t_cov, _ = best_of(lambda: fit_direct_numpy_cov(src, tgt, J))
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

    try:
        with open("/tmp/align_bench_rust.json") as f:
            rs = json.load(f)
    except OSError:
        return
    direct = rs["direct_fit_s"] + rs["transfer_s"]
    rough = rs["rough_fit_skewness_s"] + rs["transfer_s"]
    ratios = {
        "numpy_direct_plus_transfer_over_mantra": round((t_direct + t_transfer) / direct, 2),
        "numpy_rough_over_mantra_rough_skewness": round(t_rough / rs["rough_fit_skewness_s"], 2),
        "mantra_direct_fit_over_blas_pass_joint": round(rs["direct_fit_s"] / rs["blas_pass_joint_s"], 2),
        # The copy reads and writes both data sets (2 x 96 MB); the transfer reads the source
        # and writes the target (96 MB in all), so a transfer at copy speed gives 0.5.
        "mantra_transfer_over_memcpy": round(rs["transfer_s"] / rs["memcpy_s"], 2),
    }
    if "pot_linear_gw_fit_transform_s" in res:
        ratios["pot_over_mantra_rough_plus_transfer"] = round(res["pot_linear_gw_fit_transform_s"] / rough, 2)
    print(json.dumps(ratios))


if __name__ == "__main__":
    main()
