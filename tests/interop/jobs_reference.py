"""Batch jobs from a stock grpcio client (only proto/): a sweep and a direct fit submitted as
jobs and watched to their end give what the synchronous RPCs give; the sweep's points agree
with a numpy held-out computation of the paper's direct alignment at J = 1; the error codes.

Run by tests/interop/run.sh (from .ci/run).
"""
import argparse
import json

import grpc
import numpy as np

from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import alignment_pb2_grpc as apb_grpc
from mantra.v1 import dataset_pb2_grpc as dpb_grpc
from mantra.v1 import job_pb2 as jpb
from mantra.v1 import job_pb2_grpc as jpb_grpc

from interop_common import Checks, upload

check = Checks("jobs-reference")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True, help="HOST:PORT")
    args = parser.parse_args()
    channel = grpc.insecure_channel(args.server)
    datasets = dpb_grpc.DatasetServiceStub(channel)
    alignments = apb_grpc.AlignmentServiceStub(channel)
    jobs = jpb_grpc.JobServiceStub(channel)

    rng = np.random.default_rng(7)
    n = 2000
    z = rng.standard_normal((n, 3)) * [3.0, 2.0, 1.0]
    source = z @ rng.standard_normal((3, 6)) + 0.05 * rng.standard_normal((n, 6))
    target = z @ rng.standard_normal((3, 5)) + 0.05 * rng.standard_normal((n, 5))
    s = upload(datasets, "py-source", [f"s{i}" for i in range(1, 7)], source)
    t = upload(datasets, "py-target", [f"t{i}" for i in range(1, 6)], target)

    sweep = apb.SweepRequest(
        source_dataset_id=s.id, target_dataset_id=t.id, method=apb.ALIGNMENT_METHOD_DIRECT, max_dim=4
    )
    fit = apb.FitAlignmentRequest(
        source_dataset_id=s.id, target_dataset_id=t.id, method=apb.ALIGNMENT_METHOD_DIRECT, latent_dim=3
    )
    submitted = jobs.Submit(
        jpb.SubmitJobsRequest(jobs=[jpb.JobSpec(sweep=sweep), jpb.JobSpec(fit_alignment=fit)])
    ).jobs
    check(len(submitted) == 2 and all(j.id.startswith("job_") for j in submitted), "submit returns job ids")
    ids = [j.id for j in submitted]

    events = list(jobs.Watch(jpb.WatchJobsRequest(ids=ids), timeout=120))
    ended = {e.job.id: e.job for e in events if e.type == jpb.JOB_EVENT_TYPE_FINISHED}
    check(set(ended) == set(ids), "watch streams both jobs to finished")
    check(events[0].type in (jpb.JOB_EVENT_TYPE_QUEUED, jpb.JOB_EVENT_TYPE_STARTED, jpb.JOB_EVENT_TYPE_FINISHED),
          "the stream starts with the current state")

    sweep_job = jobs.Get(jpb.GetJobRequest(id=ids[0]))
    result = json.loads(sweep_job.result_json)
    sync = alignments.Sweep(sweep)
    check([p["mse"] for p in result["points"]] == [p.mse for p in sync.points], "the sweep job's points equal the RPC's")
    check(result["suggested_latent_dim"] == sync.suggested_latent_dim, "and its suggested J")

    # numpy: standardize on the training block (first 80 %), PCA, least squares, held-out MSE at J = 1.
    h = n - int(np.ceil(0.2 * n))
    def side(x):
        mu, sd = x[:h].mean(0), x[:h].std(0)
        zs = (x - mu) / sd
        w, v = np.linalg.eigh(np.cov(zs[:h].T, bias=True))
        return zs, v[:, ::-1]
    zs, vs = side(source)
    zt, vt = side(target)
    ls, lt = zs @ vs[:, :1], zt @ vt[:, :1]
    a = np.linalg.lstsq(ls[:h], lt[:h], rcond=None)[0]
    pred = ls[h:] @ a @ vt[:, :1].T
    mse = np.mean((pred - zt[h:]) ** 2)
    check(abs(mse - result["points"][0]["mse"]) < 1e-9 * max(mse, 1.0), f"held-out MSE at J = 1 matches numpy ({mse:.6g})")

    fit_job = jobs.Get(jpb.GetJobRequest(id=ids[1]))
    check(fit_job.result_id.startswith("al_") and fit_job.attempts == 1, "the fit job made an alignment")
    by_job = alignments.Get(apb.GetAlignmentRequest(id=fit_job.result_id))
    by_rpc = alignments.Fit(fit)
    check(by_job.a.data == by_rpc.a.data, "the fit job's A equals the RPC's, bit for bit")

    try:
        jobs.Cancel(jpb.CancelJobRequest(id=ids[0]))
        check(False, "cancelling a finished job fails")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.FAILED_PRECONDITION, "cancelling a finished job is FAILED_PRECONDITION")
    try:
        jobs.Get(jpb.GetJobRequest(id="job_" + "0" * 26))
        check(False, "an unknown job fails")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.NOT_FOUND, "an unknown job is NOT_FOUND")
    try:
        bad = apb.SweepRequest(source_dataset_id=s.id, target_dataset_id="ds_" + "0" * 26)
        jobs.Submit(jpb.SubmitJobsRequest(jobs=[jpb.JobSpec(sweep=sweep), jpb.JobSpec(sweep=bad)]))
        check(False, "an invalid spec fails")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.INVALID_ARGUMENT and e.details().startswith("jobs[1].target_dataset_id"),
              "an invalid spec is INVALID_ARGUMENT naming jobs[1].target_dataset_id")
    check.done()


if __name__ == "__main__":
    main()
