"""Python reference check for alignment: a grpcio client uploads paired data, fits direct and
rough alignments through AlignmentService, transforms the source, and compares with numpy:
standardize, PCA to J, least squares (direct, to 1e-6 relative) and the rough-alignment
formula (mean and covariance, to 1e-6 relative). Prints 'align-reference: N passed, 0 failed'.
"""
import argparse

import grpc
import numpy as np

from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import alignment_pb2_grpc as apb_grpc
from mantra.v1 import dataset_pb2 as pb
from mantra.v1 import dataset_pb2_grpc as pb_grpc

from interop_common import Checks, upload

check = Checks("align-reference")


def transform(stub, alignment_id, dataset_id):
    rows, parts, cols = 0, [], None
    for m in stub.Transform(apb.TransformRequest(alignment_id=alignment_id, dataset_id=dataset_id)):
        if m.columns:
            cols = len(m.columns)
        rows += m.rows
        parts.append(m.data)
    return np.frombuffer(b"".join(parts), dtype="<f8").reshape(rows, cols)


def pca(x, j):
    mu, sd = x.mean(axis=0), x.std(axis=0)
    z = (x - mu) / sd
    w, v = np.linalg.eigh(np.cov(z, rowvar=False, ddof=0))
    order = np.argsort(w)[::-1][:j]
    return mu, sd, z, w[order], v[:, order]


def rel(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True)
    args = parser.parse_args()
    channel = grpc.insecure_channel(args.server)
    datasets = pb_grpc.DatasetServiceStub(channel)
    alignments = apb_grpc.AlignmentServiceStub(channel)

    rng = np.random.default_rng(3)
    n, j = 5000, 3
    latent = rng.standard_normal((n, j)) * [3.0, 2.0, 1.0]
    source = latent @ rng.standard_normal((j, 6)) + 0.05 * rng.standard_normal((n, 6)) + 10.0
    target = latent @ rng.standard_normal((j, 5)) + 0.05 * rng.standard_normal((n, 5)) - 2.0
    s_cols = [f"q{i}" for i in range(1, 7)]
    t_cols = [f"q{i}" for i in range(1, 6)]
    s_id = upload(datasets, "ref-source", s_cols, source).id
    t_id = upload(datasets, "ref-target", t_cols, target).id

    # Direct correspondence: numpy reference.
    mu_s, sd_s, z_s, _, v_s = pca(source, j)
    mu_t, sd_t, z_t, w_t, v_t = pca(target, j)
    ls, lt = z_s @ v_s, z_t @ v_t
    a = np.linalg.lstsq(ls, lt, rcond=None)[0].T
    expected = mu_t + sd_t * ((ls @ a.T) @ v_t.T)

    fit = alignments.Fit(apb.FitAlignmentRequest(
        source_dataset_id=s_id, target_dataset_id=t_id,
        method=apb.ALIGNMENT_METHOD_DIRECT, latent_dim=j))
    got = transform(alignments, fit.id, s_id)
    check(got.shape == expected.shape, f"direct transform shape {got.shape}")
    err = rel(got, expected)
    check(err < 1e-6, f"direct transfer matches numpy to {err:.2e} relative (< 1e-6)")

    # Rough alignment: transferred mean and covariance equal the target's mean and rank-J covariance.
    rough = alignments.Fit(apb.FitAlignmentRequest(
        source_dataset_id=s_id, target_dataset_id=t_id,
        method=apb.ALIGNMENT_METHOD_ROUGH, latent_dim=j, sign_policy=apb.SIGN_POLICY_SKEWNESS))
    got = transform(alignments, rough.id, s_id)
    cov_j = (sd_t[:, None] * (v_t * w_t) @ v_t.T) * sd_t[None, :]
    err_mean = np.max(np.abs(got.mean(axis=0) - mu_t)) / np.max(np.abs(mu_t))
    err_cov = rel(np.cov(got, rowvar=False, ddof=0), cov_j)
    check(err_mean < 1e-6, f"rough transfer mean matches the target's to {err_mean:.2e}")
    check(err_cov < 1e-6, f"rough transfer covariance matches the rank-J target covariance to {err_cov:.2e}")

    # No sign policy: the search (energy distance over the 2^J patterns), reported with the
    # runner-up; the transfer still matches the target's mean and rank-J covariance.
    searched = alignments.Fit(apb.FitAlignmentRequest(
        source_dataset_id=s_id, target_dataset_id=t_id,
        method=apb.ALIGNMENT_METHOD_ROUGH, latent_dim=j))
    report = searched.sign_search
    check(searched.sign_policy == apb.SIGN_POLICY_SEARCH, "the default sign policy is search")
    check(report.criterion == "energy-distance" and report.search == "exhaustive"
          and report.patterns_evaluated == 2 ** j,
          f"exhaustive energy-distance search over {report.patterns_evaluated} patterns")
    check(report.runner_up_score >= report.score
          and abs(report.margin - (report.runner_up_score - report.score)) < 1e-12,
          f"runner-up {report.runner_up_score:.4g} >= chosen {report.score:.4g}, margin {report.margin:.3g}")
    got = transform(alignments, searched.id, s_id)
    err_cov = rel(np.cov(got, rowvar=False, ddof=0), cov_j)
    check(err_cov < 1e-6, f"searched rough transfer covariance matches to {err_cov:.2e}")

    for alignment_id in (fit.id, rough.id, searched.id):
        alignments.Delete(apb.DeleteAlignmentRequest(id=alignment_id))
    for dataset_id in (s_id, t_id):
        datasets.Delete(pb.DeleteDatasetRequest(id=dataset_id))
    check.done()


if __name__ == "__main__":
    main()
