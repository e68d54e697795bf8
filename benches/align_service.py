"""Alignment through the service (not a test): fit and transform timings on 200k×32 → 200k×28
paired data already uploaded, beside the numpy in-memory pipelines on the same arrays in the same
run (`numpy_peer` of scripts/align_bench.py), and the server's peak RSS (VmHWM) while it fits
data sets of 1M and 10M rows, to show whether memory grows with N. For the transform it also
prints the CPU both processes spend per call and its floor with this client: the same number
of bytes downloaded as a stored data set.

  mantra serve --addr 127.0.0.1:50600 --db sqlite:///tmp/bench.db &
  python benches/align_service.py --server 127.0.0.1:50600 --pid $!   (stubs on PYTHONPATH)
"""
import argparse
import os
import sys
import time

import grpc
import numpy as np

from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import alignment_pb2_grpc as apb_grpc
from mantra.v1 import dataset_pb2 as pb
from mantra.v1 import dataset_pb2_grpc as pb_grpc

CHUNK = 4 << 20

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scripts"))
from align_bench import numpy_peer  # noqa: E402


def upload(stub, name, array):
    cols = [f"c{i}" for i in range(array.shape[1])]

    def requests():
        yield pb.UploadRequest(header=pb.UploadHeader(name=name, columns=[pb.Column(name=c) for c in cols]))
        rows_per = max(1, CHUNK // (8 * array.shape[1]))
        for i in range(0, array.shape[0], rows_per):
            yield pb.UploadRequest(data=np.ascontiguousarray(array[i : i + rows_per], dtype="<f8").tobytes())

    return stub.Upload(requests()).id


def paired(n, ds, dt, j, seed):
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, j))
    s = z @ rng.standard_normal((j, ds)) + 0.1 * rng.standard_normal((n, ds))
    t = z @ rng.standard_normal((j, dt)) + 0.1 * rng.standard_normal((n, dt))
    return s, t


def hwm_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid):
    """User + system CPU seconds of process `pid` so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--server", required=True)
    p.add_argument("--pid", type=int, required=True)
    p.add_argument("--big-rows", type=int, default=10_000_000)
    args = p.parse_args()
    opts = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
    ch = grpc.insecure_channel(args.server, options=opts)
    ds, al = pb_grpc.DatasetServiceStub(ch), apb_grpc.AlignmentServiceStub(ch)

    s, t = paired(200_000, 32, 28, 20, 1)
    sid, tid = upload(ds, "s200k", s), upload(ds, "t200k", t)
    peer, _ = numpy_peer(s, t, 18)
    service = {}
    for method, name in [(apb.ALIGNMENT_METHOD_DIRECT, "direct"), (apb.ALIGNMENT_METHOD_ROUGH, "rough")]:
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            fit = al.Fit(apb.FitAlignmentRequest(source_dataset_id=sid, target_dataset_id=tid, method=method, latent_dim=18))
            best = min(best, time.perf_counter() - t0)
        print(f"service {name} fit 200k×32→28, J=18: {best:.3f} s (best of 3)")
        service[f"{name}_fit_s"] = best
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        n = sum(m.rows for m in al.Transform(apb.TransformRequest(alignment_id=fit.id, dataset_id=sid)))
        best = min(best, time.perf_counter() - t0)
    print(f"service transform 200k rows streamed back: {best:.3f} s (best of 3, {n} rows)")
    service["transfer_s"] = best
    # Where the transform's time goes: the CPU of both processes per call (they share the
    # machine's cores), and the floor this client sets, the same bytes downloaded.
    req = apb.TransformRequest(alignment_id=fit.id, dataset_id=sid)
    calls = 10
    s0, c0, t0 = cpu_s(args.pid), time.process_time(), time.perf_counter()
    for _ in range(calls):
        for _m in al.Transform(req):
            pass
    wall = (time.perf_counter() - t0) / calls
    print(
        f"transform CPU per call over {calls} calls: server {(cpu_s(args.pid) - s0) / calls * 1e3:.1f} ms, "
        f"this client {(time.process_time() - c0) / calls * 1e3:.1f} ms, wall {wall * 1e3:.1f} ms"
    )
    out_id = upload(ds, "transform-sized", np.zeros((n, 28)))
    floor = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _m in ds.Download(pb.DownloadDatasetRequest(id=out_id)):
            pass
        floor = min(floor, time.perf_counter() - t0)
    ds.Delete(pb.DeleteDatasetRequest(id=out_id))
    print(
        f"floor: this client downloading the same {n * 28 * 8 / 1e6:.1f} MB: {floor:.3f} s (best of 3); "
        f"transform / floor = {best / floor:.2f}, numpy transfer / floor = {peer['transfer_s'] / floor:.2f}"
    )
    for key in ("direct_fit_s", "rough_fit_s", "transfer_s"):
        print(
            f"numpy in-memory {key[:-2]} (same arrays, same run): {peer[key]:.3f} s; "
            f"numpy / service = {peer[key] / service[key]:.2f}"
        )

    for rows in (1_000_000, args.big_rows):
        s, t = paired(rows, 8, 7, 5, 2)
        sid, tid = upload(ds, f"s{rows}", s), upload(ds, f"t{rows}", t)
        del s, t
        before = hwm_mb(args.pid)
        t0 = time.perf_counter()
        al.Fit(apb.FitAlignmentRequest(source_dataset_id=sid, target_dataset_id=tid, method=apb.ALIGNMENT_METHOD_DIRECT, latent_dim=5))
        took = time.perf_counter() - t0
        print(f"direct fit {rows}×8→7: {took:.2f} s; server peak RSS before {before:.0f} MB, after {hwm_mb(args.pid):.0f} MB")
        ds.Delete(pb.DeleteDatasetRequest(id=sid))
        ds.Delete(pb.DeleteDatasetRequest(id=tid))


if __name__ == "__main__":
    main()
