"""Fixture for mantra's LPA (Local Procrustes Analysis) tests, made with numpy and scikit-learn.

Run: .venv/bin/python scripts/lpa_fixture.py  (writes src/align/fixtures/lpa_fixture.json)
  (venv: python3 -m venv .venv && .venv/bin/pip install numpy scikit-learn)

LPA = local linear maps blended by a Gaussian mixture. Pipeline (the reference the Rust code
must match), for paired rows S (N x Ds), T (N x Dt), K clusters, latent dim J, ridge 0:
  1. Global source standardization (mean, population std, ddof = 0): z_s = (S - mu_s) / sd_s;
     global source PCA by eigh of the population covariance z_s^T z_s / N, eigenvalues
     decreasing, V_s = first J eigenvectors; clustering space c = z_s V_s (N x J).
  2. GaussianMixture(n_components=K, covariance_type='full', reg_covar=1e-6, tol=1e-12,
     max_iter=2000, n_init=1, init_params='kmeans', random_state=0) fitted on c;
     labels = gm.predict(c). (sklearn's covariances_ include the + reg_covar * I.)
  3. Per cluster k (its n_k rows), the local "direct" fit: standardize both sides with the
     cluster's own mean and population std; C_ss, C_tt, C_ts = population covariances of the
     standardized cluster data; V_sk, V_tk = first J eigenvectors of C_ss, C_tt;
     Sig_ss = V_sk^T C_ss V_sk, Sig_ts = V_tk^T C_ts V_sk, A_k = Sig_ts Sig_ss^-1,
     M_k = V_tk A_k V_sk^T;  f_k(x) = mu_tk + sd_tk * (M_k (x - mu_sk) / sd_sk).
     Reverse: B_k = Sig_st Sig_tt^-1, N_k = V_sk B_k V_tk^T;
     g_k(y) = mu_sk + sd_sk * (N_k (y - mu_tk) / sd_tk).
     (With J = D this is ordinary least squares with intercept; asserted below for case 1.)
  4. Forward: c(x) with the GLOBAL mu_s, sd_s, V_s; r_k(x) = gm.predict_proba(c(x));
     prediction = sum_k r_k(x) f_k(x).
  5. Inverse: global target standardization + PCA exactly as in step 1 (all N rows),
     c_t(y) = ((y - mu_t) / sd_t) V_t; a second mixture from the partition of step 2 (no EM):
     weight n_k / N, mean and population covariance (ddof = 0) of the cluster's c_t rows,
     covariance + 1e-6 I; r'_k(y) proportional to w_k N(c_t(y); m_k, S_k);
     inverse prediction = sum_k r'_k(y) g_k(y).

Data: each case draws well-separated Gaussian pieces (centres ~10 units apart, blob std ~1),
200 rows per piece, stored in blocks piece after piece; target of piece k =
A_k x + b_k + 0.01 noise. Source and target values (training and test) are rounded to 6
decimals *before* fitting, so the stored inputs are exactly the inputs used (keeps the file
small); all outputs are full precision. Test rows: 50 fresh pairs from the pieces (piece
i % K for test row i), then 10 "midway" rows. A midway source row lies on the segment between
the source centres of a pair (a, b) of pieces, a midway target row on the segment between the
target centres A_k c_k + b_k of a (possibly different) pair whose segment no third
inverse-mixture component dominates; each sits where the log-odds of component a against b
(forward mixture for the source, inverse mixture for the target) equal a draw from
U(-2.5, 2.5), found by bisection, so the blending mixes. Midway source and target rows are
NOT pairs of one another; they only serve as inputs to the forward and inverse predictions.
The EM starts (k-means) on the true partition, so its fixed point is the hard-partition
moments (mean, population covariance + 1e-6 I, n_k / N) to ~1e-14.

Clusters are relabelled so that they are numbered in the order of their first training row
(label of row 0 is 0); every per-cluster array in the fixture uses that numbering.
Eigenvector signs differ between numpy and the Rust code: exported components follow the
convention "largest-|entry| of each eigenvector is positive" (means / covariances in c-space
use that convention), and the mixtures are also exported sign-invariantly in standardized
space (means_z = V m, covariances_z = V S V^T). The local maps M_k, N_k are sign-invariant.

JSON layout: {"generator", "numpy", "sklearn", "cases": [case, ...]}; each case has
  name, seed, n, ds, dt, k, j; source [n][ds], target [n][dt]; labels [n] (relabelled);
  cluster_rows [k]; weights [k] (gm.weights_); lower_bound, n_iter, converged (gm's),
  mean_log_likelihood (gm.score(c)); mean_s, scale_s [ds]; eigenvalues_s [ds] (all,
  decreasing, ddof 0); components_s [j][ds] (rows = eigenvectors); means [k][j],
  covariances [k][j][j] (gm's, in c-space); means_z [k][ds], covariances_z [k][ds][ds];
  local [k] of {mean_s, scale_s [ds], mean_t, scale_t [dt], m_forward [dt][ds] (M_k),
  m_inverse [ds][dt] (N_k)}; mean_t, scale_t [dt]; eigenvalues_t [dt]; components_t [j][dt];
  inverse_weights [k]; inverse_means_z [k][dt]; inverse_covariances_z [k][dt][dt]
  (incl. the 1e-6 I); train_predictions [n][dt]; test_source [60][ds]; test_target [60][dt];
  test_pieces, test_target_pieces [60] of [piece] or [a, b] (midway); test_predictions
  [60][dt]; test_inverse_predictions [60][ds]; test_responsibilities [60][k] (forward);
  test_inverse_responsibilities [60][k].
"""

import json
import pathlib

import numpy as np
import scipy
import sklearn
from sklearn.mixture import GaussianMixture

REG = 1e-6


def sign_fix(v):
    """Columns of v flipped so that each column's largest-|entry| is positive."""
    idx = np.argmax(np.abs(v), axis=0)
    s = np.sign(v[idx, np.arange(v.shape[1])])
    return v * s


def std_pop(x):
    mu = x.mean(axis=0)
    sd = x.std(axis=0, ddof=0)
    return mu, sd


def top_eig(c, j):
    w, v = np.linalg.eigh(c)
    order = np.argsort(w)[::-1]
    return w[order], sign_fix(v[:, order])[:, :j]


def global_pca(x, j):
    mu, sd = std_pop(x)
    z = (x - mu) / sd
    w, v = top_eig(z.T @ z / len(z), j)
    return mu, sd, v, w


def local_fit(xs, xt, j):
    n = len(xs)
    mus, sds = std_pop(xs)
    mut, sdt = std_pop(xt)
    zs, zt = (xs - mus) / sds, (xt - mut) / sdt
    css, ctt, cts = zs.T @ zs / n, zt.T @ zt / n, zt.T @ zs / n
    _, vs = top_eig(css, j)
    _, vt = top_eig(ctt, j)
    sig_ss, sig_tt, sig_ts = vs.T @ css @ vs, vt.T @ ctt @ vt, vt.T @ cts @ vs
    a = sig_ts @ np.linalg.inv(sig_ss)
    b = sig_ts.T @ np.linalg.inv(sig_tt)
    return {
        "mean_s": mus, "scale_s": sds, "mean_t": mut, "scale_t": sdt,
        "m_forward": vt @ a @ vs.T,  # Dt x Ds
        "m_inverse": vs @ b @ vt.T,  # Ds x Dt
    }


def f_local(loc, x):
    return loc["mean_t"] + loc["scale_t"] * (((x - loc["mean_s"]) / loc["scale_s"]) @ loc["m_forward"].T)


def g_local(loc, y):
    return loc["mean_s"] + loc["scale_s"] * (((y - loc["mean_t"]) / loc["scale_t"]) @ loc["m_inverse"].T)


def log_gauss(x, m, s):
    l = np.linalg.cholesky(s)
    d = np.linalg.solve(l, (x - m).T)
    return -0.5 * (x.shape[1] * np.log(2 * np.pi) + 2 * np.log(np.diag(l)).sum() + (d * d).sum(axis=0))


def responsibilities(x, w, means, covs):
    lp = np.stack([np.log(w[k]) + log_gauss(x, means[k], covs[k]) for k in range(len(w))], axis=1)
    lp -= lp.max(axis=1, keepdims=True)
    p = np.exp(lp)
    return p / p.sum(axis=1, keepdims=True)


def ols_predict(x, y, xq):
    x1 = np.hstack([x, np.ones((len(x), 1))])
    coef, *_ = np.linalg.lstsq(x1, y, rcond=None)
    return np.hstack([xq, np.ones((len(xq), 1))]) @ coef


def rows(a):
    return [[float(v) for v in r] for r in np.asarray(a)]


def make_case(name, seed, centres, blob, maps, j, pairs, rng):
    """centres: K x Ds; blob(k, n) -> n x Ds offsets; maps: list of (A_k, b_k)."""
    k_n = len(centres)
    per = 200
    src = np.vstack([centres[k] + blob(k, per) for k in range(k_n)])
    piece = np.repeat(np.arange(k_n), per)

    def true_map(k, x):
        a, b = maps[k]
        return x @ a.T + b

    tgt = np.vstack([true_map(k, src[piece == k]) for k in range(k_n)])
    tgt = tgt + 0.01 * rng.normal(size=tgt.shape)
    src, tgt = np.round(src, 6), np.round(tgt, 6)
    n, ds = src.shape
    dt = tgt.shape[1]

    # 1-2: global source PCA, mixture
    mu_s, sd_s, v_s, eig_s = global_pca(src, j)
    c = ((src - mu_s) / sd_s) @ v_s
    gm = GaussianMixture(n_components=k_n, covariance_type="full", reg_covar=REG, tol=1e-12,
                         max_iter=2000, n_init=1, init_params="kmeans", random_state=0).fit(c)
    raw = gm.predict(c)
    first = []
    for lab in raw:
        if lab not in first:
            first.append(int(lab))
    assert len(first) == k_n, "a mixture component owns no training row"
    old = np.array(first)  # old[new] = sklearn's component index
    new_of_old = np.empty(k_n, dtype=int)
    new_of_old[old] = np.arange(k_n)
    labels = new_of_old[raw]
    assert (labels == piece).all(), f"{name}: EM did not recover the pieces"
    w, means, covs = gm.weights_[old], gm.means_[old], gm.covariances_[old]

    def resp_fwd(x):
        cx = ((x - mu_s) / sd_s) @ v_s
        r = gm.predict_proba(cx)[:, old]
        mine = responsibilities(cx, w, means, covs)
        assert np.allclose(r, mine, rtol=0, atol=1e-12), np.abs(r - mine).max()
        return r

    # 3: local fits
    locs = [local_fit(src[labels == k], tgt[labels == k], j) for k in range(k_n)]
    if j == ds == dt:
        for k in range(k_n):
            xs, xt = src[labels == k], tgt[labels == k]
            assert np.allclose(f_local(locs[k], xs), ols_predict(xs, xt, xs), rtol=0, atol=1e-9)
            assert np.allclose(g_local(locs[k], xt), ols_predict(xt, xs, xt), rtol=0, atol=1e-9)

    def predict(x):
        r = resp_fwd(x)
        return sum(r[:, [k]] * f_local(locs[k], x) for k in range(k_n)), r

    # 5: inverse mixture from the partition
    mu_t, sd_t, v_t, eig_t = global_pca(tgt, j)
    ct = ((tgt - mu_t) / sd_t) @ v_t
    counts = np.bincount(labels, minlength=k_n)
    w_inv = counts / n
    m_inv = np.stack([ct[labels == k].mean(axis=0) for k in range(k_n)])
    s_inv = np.stack([np.cov(ct[labels == k].T, ddof=0).reshape(j, j) + REG * np.eye(j) for k in range(k_n)])

    def inverse(y):
        r = responsibilities(((y - mu_t) / sd_t) @ v_t, w_inv, m_inv, s_inv)
        return sum(r[:, [k]] * g_local(locs[k], y) for k in range(k_n)), r

    # test rows: 50 from the pieces, 10 midway
    n_test = 50
    tp = np.arange(n_test) % k_n
    ts = np.vstack([centres[k] + blob(k, 1) for k in tp])
    tt = np.vstack([true_map(k, ts[i:i + 1]) for i, k in enumerate(tp)])
    # log-odds of components a vs b of a mixture, in its own latent space
    def log_odds(z, a, b, w_, m_, s_):
        return (np.log(w_[a]) + log_gauss(z, m_[a], s_[a]) - np.log(w_[b]) - log_gauss(z, m_[b], s_[b]))[0]

    def balance(p0, p1, h):
        """The point on the segment p0-p1 where the log-odds h equal u ~ U(-2.5, 2.5)."""
        u = rng.uniform(-2.5, 2.5)
        lo, hi = 0.0, 1.0
        assert h(p0) > u > h(p1)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if h(p0 + mid * (p1 - p0)) > u else (lo, mid)
        return p0 + 0.5 * (lo + hi) * (p1 - p0)

    def clear_pairs(cen, resp):
        """Pairs (a, b) whose segment no third component ever dominates (grid check)."""
        ok = []
        for a in range(k_n):
            for b in range(a + 1, k_n):
                seg = cen[a] + np.linspace(0, 1, 401)[:, None] * (cen[b] - cen[a])
                r = resp(seg)
                if np.delete(r, [a, b], axis=1).sum(axis=1).max() < 1e-6:
                    ok.append((a, b))
        return ok

    t_centres = np.stack([true_map(k, centres[k][None, :])[0] for k in range(k_n)])
    t_pairs = clear_pairs(t_centres, lambda y: inverse(y)[1])
    assert set(pairs) <= set(clear_pairs(centres, resp_fwd)) and len(t_pairs) >= 2, t_pairs
    mid_s, mid_t, mid_pairs, mid_t_pairs = [], [], [], []
    for i in range(10):
        a, b = pairs[i % len(pairs)]
        mid_s.append(balance(centres[a], centres[b], lambda x: log_odds(
            (((x - mu_s) / sd_s) @ v_s)[None, :], a, b, w, means, covs)))
        mid_pairs.append([a, b])
        a, b = t_pairs[i % len(t_pairs)]
        mid_t.append(balance(t_centres[a], t_centres[b], lambda y: log_odds(
            (((y - mu_t) / sd_t) @ v_t)[None, :], a, b, w_inv, m_inv, s_inv)))
        mid_t_pairs.append([a, b])
    ts = np.vstack([ts, np.array(mid_s)])
    tt = np.vstack([tt + 0.01 * rng.normal(size=tt.shape), np.array(mid_t)])
    ts, tt = np.round(ts, 6), np.round(tt, 6)

    train_pred, _ = predict(src)
    test_pred, test_r = predict(ts)
    test_inv, test_r_inv = inverse(tt)

    vsi = [v_s @ means[k] for k in range(k_n)]
    vsc = [v_s @ covs[k] @ v_s.T for k in range(k_n)]
    case = {
        "name": name, "seed": seed, "n": n, "ds": ds, "dt": dt, "k": k_n, "j": j,
        "source": rows(src), "target": rows(tgt),
        "labels": labels.tolist(), "cluster_rows": counts.tolist(),
        "weights": w.tolist(),
        "lower_bound": float(gm.lower_bound_), "n_iter": int(gm.n_iter_),
        "converged": bool(gm.converged_),
        "mean_log_likelihood": float(gm.score(c)),
        "mean_s": mu_s.tolist(), "scale_s": sd_s.tolist(),
        "eigenvalues_s": eig_s.tolist(), "components_s": rows(v_s.T),
        "means": rows(means), "covariances": [rows(s) for s in covs],
        "means_z": rows(vsi), "covariances_z": [rows(s) for s in vsc],
        "local": [{key: (rows(val) if val.ndim == 2 else val.tolist()) for key, val in loc.items()}
                  for loc in locs],
        "mean_t": mu_t.tolist(), "scale_t": sd_t.tolist(),
        "eigenvalues_t": eig_t.tolist(), "components_t": rows(v_t.T),
        "inverse_weights": w_inv.tolist(),
        "inverse_means_z": rows([v_t @ m for m in m_inv]),
        "inverse_covariances_z": [rows(v_t @ s @ v_t.T) for s in s_inv],
        "train_predictions": rows(train_pred),
        "test_source": rows(ts), "test_target": rows(tt),
        "test_pieces": [[int(k)] for k in tp] + mid_pairs,
        "test_target_pieces": [[int(k)] for k in tp] + mid_t_pairs,
        "test_predictions": rows(test_pred),
        "test_inverse_predictions": rows(test_inv),
        "test_responsibilities": rows(test_r),
        "test_inverse_responsibilities": rows(test_r_inv),
    }
    stats = {
        "train_max_abs_err": float(np.abs(train_pred - tgt).max()),
        "test_max_abs_err_pieces": float(np.abs(test_pred[:n_test] - tt[:n_test]).max()),
        "test_inv_max_abs_err_pieces": float(np.abs(test_inv[:n_test] - ts[:n_test]).max()),
        "midway_resp_top2": np.round(np.sort(test_r[n_test:], axis=1)[:, ::-1][:, :2], 3).tolist(),
        "midway_inv_resp_top2": np.round(np.sort(test_r_inv[n_test:], axis=1)[:, ::-1][:, :2], 3).tolist(),
        "midway_resp_other_max": float(np.sort(test_r[n_test:], axis=1)[:, :-2].sum(axis=1).max()),
        "midway_inv_resp_other_max": float(np.sort(test_r_inv[n_test:], axis=1)[:, :-2].sum(axis=1).max()),
        "min_max_resp_piece_rows": float(test_r[:n_test].max(axis=1).min()),
        "min_max_inv_resp_piece_rows": float(test_r_inv[:n_test].max(axis=1).min()),
    }
    return case, stats


def rotation(rng, d):
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    return q * np.sign(np.diag(r))


def case_piecewise3():
    seed = 20261216
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 1.0, -2.0], [3.0, 9.0, 4.0]])
    rots = [rotation(rng, 3) for _ in range(3)]
    scales = np.array([1.0, 0.8, 0.6])

    def blob(k, n):
        return (rng.normal(size=(n, 3)) * scales) @ rots[k].T

    maps = [(rng.normal(size=(3, 3)), 5.0 * rng.normal(size=3)) for _ in range(3)]
    return make_case("piecewise3", seed, centres, blob, maps, 3, [(0, 1), (0, 2), (1, 2)], rng)


def case_piecewise4_j2():
    seed = 20261217
    rng = np.random.default_rng(seed)
    plane = rotation(rng, 4)[:, :2]  # 4 x 2, orthonormal columns
    quad = np.array([[0.0, 0.0], [11.0, 0.0], [1.0, 10.0], [12.0, 11.0]])
    centres = quad @ plane.T + np.array([2.0, -1.0, 0.5, 3.0])
    local_planes = [rotation(rng, 4)[:, :2] for _ in range(4)]
    scales = np.array([1.0, 0.7])

    def blob(k, n):
        return (rng.normal(size=(n, 2)) * scales) @ local_planes[k].T + 0.003 * rng.normal(size=(n, 4))

    maps = [(rng.normal(size=(3, 4)), 5.0 * rng.normal(size=3)) for _ in range(4)]
    return make_case("piecewise4_j2", seed, centres, blob, maps, 2, [(0, 1), (0, 2), (1, 3), (2, 3)], rng)


cases, all_stats = [], []
for make in (case_piecewise3, case_piecewise4_j2):
    case, stats = make()
    cases.append(case)
    all_stats.append(stats)
out = {
    "generator": f"numpy {np.__version__}, scikit-learn {sklearn.__version__}, scipy {scipy.__version__}",
    "numpy": np.__version__, "sklearn": sklearn.__version__,
    "cases": cases,
}
path = pathlib.Path(__file__).resolve().parent.parent / "src/align/fixtures/lpa_fixture.json"
path.write_text(json.dumps(out, separators=(",", ":")) + "\n")
print(f"wrote {path} ({path.stat().st_size} bytes)")
for case, stats in zip(cases, all_stats):
    print(case["name"], "cluster_rows", case["cluster_rows"], "converged", case["converged"],
          "n_iter", case["n_iter"], "lower_bound", case["lower_bound"])
    for key, val in stats.items():
        print("  ", key, val)
