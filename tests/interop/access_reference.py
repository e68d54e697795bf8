"""Tokens, tenants and TLS from stock Python grpcio, as a notebook would use them.

Starts its own server (the binary given by --bin) with a token file and a self-signed
certificate made here with `cryptography`, then checks: TLS with the certificate as root;
UNAUTHENTICATED without a token and with a wrong one; a tenant sees its own data and another
tenant's id is NOT_FOUND; a read-only token reads but cannot write (PERMISSION_DENIED);
health needs no token; a plaintext channel to the TLS port fails.
"""
import argparse
import datetime
import hashlib
import ipaddress
import os
import secrets
import subprocess
import sys
import tempfile
import time

import grpc
import numpy as np
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from grpc_health.v1 import health_pb2, health_pb2_grpc

from interop_common import Checks, upload
from mantra.v1 import dataset_pb2 as pb
from mantra.v1 import dataset_pb2_grpc as pb_grpc


def self_signed(directory):
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_pem = cert.public_bytes(serialization.Encoding.PEM)
    key_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    paths = (os.path.join(directory, "cert.pem"), os.path.join(directory, "key.pem"))
    for path, data in zip(paths, (cert_pem, key_pem)):
        with open(path, "wb") as f:
            f.write(data)
    return cert_pem, paths


def entry(token, tenant, read_only):
    digest = hashlib.sha256(token.encode()).hexdigest()
    return f'[[token]]\nsha256 = "{digest}"\ntenant = "{tenant}"\nread_only = {str(read_only).lower()}\n'


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bin", required=True)
    args = parser.parse_args()
    check = Checks("access-reference")
    work = tempfile.mkdtemp()
    cert_pem, (cert, key) = self_signed(work)
    team_a, team_b, reader = (f"mt_{secrets.token_hex(32)}" for _ in range(3))
    tokens = os.path.join(work, "tokens.toml")
    with open(tokens, "w") as f:
        f.write(entry(team_a, "team-a", False) + entry(team_b, "team-b", False) + entry(reader, "team-a", True))
    server = subprocess.Popen(
        [args.bin, "serve", "--addr", "127.0.0.1:0", "--db", f"sqlite://{work}/access.db",
         "--auth-tokens", tokens, "--tls-cert", cert, "--tls-key", key],
        stdout=subprocess.PIPE, stderr=open(os.path.join(work, "server.log"), "wb"),
    )
    try:
        line = server.stdout.readline().decode()
        addr = line.strip().removeprefix("mantra listening on ")
        port = addr.rsplit(":", 1)[1]
        target = f"localhost:{port}"
        channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=cert_pem))
        grpc.channel_ready_future(channel).result(timeout=10)
        datasets = pb_grpc.DatasetServiceStub(channel)

        def auth(token):
            return [("authorization", f"Bearer {token}")]

        def code_of(call):
            try:
                call()
                return grpc.StatusCode.OK
            except grpc.RpcError as e:
                return e.code()

        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""))
        check(health.status == health_pb2.HealthCheckResponse.SERVING, "health over TLS without a token")
        check(code_of(lambda: datasets.List(pb.ListDatasetsRequest())) == grpc.StatusCode.UNAUTHENTICATED,
              "no token is UNAUTHENTICATED")
        check(code_of(lambda: datasets.List(pb.ListDatasetsRequest(), metadata=auth("mt_wrong")))
              == grpc.StatusCode.UNAUTHENTICATED, "a wrong token is UNAUTHENTICATED")

        rows = np.arange(30.0).reshape(10, 3)
        header = pb.UploadRequest(header=pb.UploadHeader(name="a", columns=[pb.Column(name=c) for c in "abc"]))
        body = pb.UploadRequest(data=np.ascontiguousarray(rows, "<f8").tobytes())
        info = datasets.Upload(iter([header, body]), metadata=auth(team_a))
        check(info.rows == 10, "team-a uploads over TLS")
        mine = datasets.List(pb.ListDatasetsRequest(), metadata=auth(team_a)).datasets
        check([d.id for d in mine] == [info.id], "team-a lists its data set")
        check(len(datasets.List(pb.ListDatasetsRequest(), metadata=auth(team_b)).datasets) == 0,
              "team-b lists nothing")
        check(code_of(lambda: datasets.Get(pb.GetDatasetRequest(id=info.id), metadata=auth(team_b)))
              == grpc.StatusCode.NOT_FOUND, "team-a's id is NOT_FOUND for team-b")
        got = datasets.Get(pb.GetDatasetRequest(id=info.id), metadata=auth(reader))
        check(got.sha256 == info.sha256, "the read-only token reads team-a's data")
        check(code_of(lambda: datasets.Delete(pb.DeleteDatasetRequest(id=info.id), metadata=auth(reader)))
              == grpc.StatusCode.PERMISSION_DENIED, "the read-only token cannot delete")
        check(code_of(lambda: upload(datasets, "x", ["a"], np.zeros((2, 1)))) == grpc.StatusCode.UNAUTHENTICATED,
              "an upload without a token is refused")
        plain = grpc.insecure_channel(target)
        check(code_of(lambda: pb_grpc.DatasetServiceStub(plain).List(pb.ListDatasetsRequest(), timeout=5))
              == grpc.StatusCode.UNAVAILABLE, "plaintext to the TLS port fails")
        check.done()
    finally:
        server.terminate()
        code = server.wait(timeout=30)
        if code != 0:
            print(f"the server exited {code}", file=sys.stderr)
            sys.exit(1)


if __name__ == "__main__":
    main()
