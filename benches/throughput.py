"""Python-client half of benches/dataset_throughput.rs: prints upload=MB/s and download=MB/s."""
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

start = time.perf_counter()
parts = [m.data for m in stub.Download(pb.DownloadDatasetRequest(id=info.id))]
got = np.frombuffer(b"".join(parts), dtype="<f8").reshape(info.rows, info.cols)
download = len(data) / 1e6 / (time.perf_counter() - start)
assert got.tobytes() == data
stub.Delete(pb.DeleteDatasetRequest(id=info.id))
print(f"upload={upload:.1f}")
print(f"download={download:.1f}")
