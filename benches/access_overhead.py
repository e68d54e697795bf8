"""What tokens and TLS cost a small call: GetDataset from Python grpcio against two servers
started side by side, one open and plaintext, one with a token file and TLS, calls
interleaved so machine noise hits both alike.

    PYTHONPATH=<stubs>:tests/interop python benches/access_overhead.py --bin target/release/mantra [--calls 3000]

Needs grpcio and cryptography (the interop venv has both: tests/interop/run.sh). Prints the
p50 and p99 of each and their ratio.
"""
import argparse
import hashlib
import os
import secrets
import subprocess
import tempfile
import time

import grpc
import numpy as np

from access_reference import self_signed
from mantra.v1 import dataset_pb2 as pb
from mantra.v1 import dataset_pb2_grpc as pb_grpc


def start(binary, work, name, extra):
    server = subprocess.Popen(
        [binary, "serve", "--addr", "127.0.0.1:0", "--db", f"sqlite://{work}/{name}.db", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
    )
    addr = server.stdout.readline().decode().strip().removeprefix("mantra listening on ")
    return server, addr.rsplit(":", 1)[1]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bin", required=True)
    parser.add_argument("--calls", type=int, default=3000)
    args = parser.parse_args()
    work = tempfile.mkdtemp()
    cert_pem, (cert, key) = self_signed(work)
    token = f"mt_{secrets.token_hex(32)}"
    with open(os.path.join(work, "tokens.toml"), "w") as f:
        f.write(f'[[token]]\nsha256 = "{hashlib.sha256(token.encode()).hexdigest()}"\ntenant = "bench"\n')
    open_server, open_port = start(args.bin, work, "open", [])
    secure_server, secure_port = start(
        args.bin, work, "secure",
        ["--auth-tokens", f"{work}/tokens.toml", "--tls-cert", cert, "--tls-key", key],
    )
    try:
        plain = pb_grpc.DatasetServiceStub(grpc.insecure_channel(f"127.0.0.1:{open_port}"))
        secure = pb_grpc.DatasetServiceStub(grpc.secure_channel(
            f"localhost:{secure_port}", grpc.ssl_channel_credentials(root_certificates=cert_pem)))
        meta = [("authorization", f"Bearer {token}")]
        header = pb.UploadRequest(header=pb.UploadHeader(name="d", columns=[pb.Column(name="a")]))
        body = pb.UploadRequest(data=np.zeros(4, "<f8").tobytes())
        open_id = plain.Upload(iter([header, body])).id
        secure_id = secure.Upload(iter([header, body]), metadata=meta).id
        calls = {
            "open, plaintext": lambda: plain.Get(pb.GetDatasetRequest(id=open_id)),
            "tokens + TLS": lambda: secure.Get(pb.GetDatasetRequest(id=secure_id), metadata=meta),
        }
        samples = {k: [] for k in calls}
        for _ in range(200):  # warm-up
            for call in calls.values():
                call()
        for _ in range(args.calls):
            for name, call in calls.items():
                t0 = time.perf_counter()
                call()
                samples[name].append(time.perf_counter() - t0)
        p = {k: np.percentile(np.array(v) * 1e6, [50, 99]) for k, v in samples.items()}
        for name, (p50, p99) in p.items():
            print(f"{name:16s} GetDataset p50 {p50:7.1f} us  p99 {p99:7.1f} us  ({args.calls} calls)")
        (a50, a99), (b50, b99) = p["open, plaintext"], p["tokens + TLS"]
        print(f"ratio tokens+TLS / open: p50 {b50 / a50:.2f}x  p99 {b99 / a99:.2f}x")
    finally:
        for s in (open_server, secure_server):
            s.terminate()
            s.wait(timeout=30)


if __name__ == "__main__":
    main()
