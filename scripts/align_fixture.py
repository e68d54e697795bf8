"""Fixture for mantra's PCA and direct-alignment tests, made with numpy and scikit-learn.

Run: .venv/bin/python scripts/align_fixture.py  (writes src/align/fixtures/align_fixture.json)

Pipeline (the reference the Rust code must match):
  StandardScaler (ddof = 0) on each side; PCA(n_components=J) on the standardized data;
  LinearRegression on the latents (source latents -> target latents); transfer
  = scaler_t.inverse_transform(pca_t.inverse_transform(lr.predict(pca_s.transform(z_s)))).
Notes: sklearn's explained_variance_ uses ddof = 1 (Rust: ddof = 0, so multiply Rust's by
N/(N-1)); sklearn's component signs follow svd_flip, so tests compare sign-invariant
quantities or align signs first. Source column 4 is constant (StandardScaler sets its scale
to 1, as the Rust code does).
"""

import json
import pathlib

import numpy as np
import sklearn
from sklearn.decomposition import PCA
from sklearn.linear_model import LinearRegression
from sklearn.preprocessing import StandardScaler

rng = np.random.default_rng(20261214)
n, ds, dt, r, j = 80, 5, 4, 3, 3
x = (rng.exponential(size=(n, r)) - 1.0) * np.array([3.0, 2.0, 1.0])
src = x @ rng.normal(size=(r, ds)) + rng.normal(size=ds) * 5 + 0.1 * rng.normal(size=(n, ds))
src[:, 4] = 2.5
tgt = x @ rng.normal(size=(r, dt)) + rng.normal(size=dt) * 5 + 0.1 * rng.normal(size=(n, dt))

sc_s, sc_t = StandardScaler().fit(src), StandardScaler().fit(tgt)
zs, zt = sc_s.transform(src), sc_t.transform(tgt)
pca_s, pca_t = PCA(n_components=j).fit(zs), PCA(n_components=j).fit(zt)
s, t = pca_s.transform(zs), pca_t.transform(zt)
lr = LinearRegression().fit(s, t)
transferred = sc_t.inverse_transform(pca_t.inverse_transform(lr.predict(s)))
recon_s = pca_s.inverse_transform(s)  # standardized units
recon_t = pca_t.inverse_transform(t)
eig_s = np.sort(np.linalg.eigvalsh(np.cov(zs.T, ddof=0)))[::-1]
eig_t = np.sort(np.linalg.eigvalsh(np.cov(zt.T, ddof=0)))[::-1]

out = {
    "generator": f"numpy {np.__version__}, scikit-learn {sklearn.__version__}",
    "n": n, "ds": ds, "dt": dt, "j": j,
    "source": src.ravel().tolist(), "target": tgt.ravel().tolist(),
    "mean_s": sc_s.mean_.tolist(), "scale_s": sc_s.scale_.tolist(),
    "mean_t": sc_t.mean_.tolist(), "scale_t": sc_t.scale_.tolist(),
    "explained_variance_s_ddof1": pca_s.explained_variance_.tolist(),
    "explained_variance_t_ddof1": pca_t.explained_variance_.tolist(),
    "explained_variance_ratio_s": pca_s.explained_variance_ratio_.tolist(),
    "explained_variance_ratio_t": pca_t.explained_variance_ratio_.tolist(),
    "eigenvalues_s_all": eig_s.tolist(), "eigenvalues_t_all": eig_t.tolist(),
    "components_s": pca_s.components_.ravel().tolist(),
    "components_t": pca_t.components_.ravel().tolist(),
    "reconstruction_s": recon_s.ravel().tolist(),
    "reconstruction_t": recon_t.ravel().tolist(),
    "a": lr.coef_.ravel().tolist(),
    "intercept": lr.intercept_.tolist(),
    "transferred": transferred.ravel().tolist(),
}
path = pathlib.Path(__file__).resolve().parent.parent / "src/align/fixtures/align_fixture.json"
path.write_text(json.dumps(out, indent=None) + "\n")
print(f"wrote {path} ({path.stat().st_size} bytes)")
