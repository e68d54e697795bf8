"""Python-client half of benches/dataset_throughput.rs: prints upload=, download= (messages
received and counted, as the Rust client does), download_kept= (received into one array) and
download_raw= (grpcio's messages as raw bytes, not parsed: the floor any client on grpcio
sets), in MB/s. The three downloads run interleaved, best of 3 each."""
import argparse
import time

import grpc
import numpy as np

from mantra.v1 import dataset_pb2 as pb
from mantra.v1 import dataset_pb2_grpc as pb_grpc

CHUNK = 4 << 20

parser = argparse.ArgumentParser()
parser.add_argument("--server", required=True)
parser.add_argument("--megabytes", type=int, default=256)
args = parser.parse_args()

cols = 32
rows = args.megabytes * 1_000_000 // (8 * cols)
array = np.sin(np.arange(rows * cols, dtype="<f8")).reshape(rows, cols)
data = array.tobytes()
opts = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
stub = pb_grpc.DatasetServiceStub(grpc.insecure_channel(args.server, options=opts))


def requests():
    yield pb.UploadRequest(header=pb.UploadHeader(name="pybench", columns=[pb.Column(name=f"c{i}") for i in range(cols)]))
    view = memoryview(data)
    for start in range(0, len(data), CHUNK):
        yield pb.UploadRequest(data=bytes(view[start : start + CHUNK]))


start = time.perf_counter()
info = stub.Upload(requests())
upload = len(data) / 1e6 / (time.perf_counter() - start)


def download_streamed():
    """Receives every message and counts its bytes, as the Rust client of the bench does."""
    received = 0
    for m in stub.Download(pb.DownloadDatasetRequest(id=info.id)):
        received += len(m.data)
    assert received == len(data)


def download_kept():
    """Receives the data set into one array allocated by numpy (docs/user-guide.md)."""
    out = np.empty((info.rows, info.cols), dtype="<f8")
    flat = out.reshape(-1).view(np.uint8)
    at = 0
    for m in stub.Download(pb.DownloadDatasetRequest(id=info.id)):
        flat[at : at + len(m.data)] = np.frombuffer(m.data, dtype=np.uint8)
        at += len(m.data)
    assert at == len(data)
    return out


raw_download = grpc.insecure_channel(args.server, options=opts).unary_stream(
    "/mantra.v1.DatasetService/Download",
    request_serializer=pb.DownloadDatasetRequest.SerializeToString,
    response_deserializer=None,
)


def download_raw():
    """Receives every message as grpcio hands it over (serialized bytes, not parsed)."""
    received = 0
    for m in raw_download(pb.DownloadDatasetRequest(id=info.id)):
        received += len(m)
    assert received > len(data)


def best_rates(jobs, repeats=3):
    """MB/s of the fastest of `repeats` runs of each job, the jobs interleaved so that all
    see the same machine (the first round may find pages outside the cache)."""
    best = [float("inf")] * len(jobs)
    for _ in range(repeats):
        for k, job in enumerate(jobs):
            start = time.perf_counter()
            job()
            best[k] = min(best[k], time.perf_counter() - start)
    return [len(data) / 1e6 / b for b in best]


download, kept, raw = best_rates([download_streamed, download_kept, download_raw])
assert download_kept().tobytes() == data
stub.Delete(pb.DeleteDatasetRequest(id=info.id))
print(f"upload={upload:.1f}")
print(f"download={download:.1f}")
print(f"download_kept={kept:.1f}")
print(f"download_raw={raw:.1f}")
