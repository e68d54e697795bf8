"""Helpers shared by the Python interop checks: uploading a numpy array and counting checks."""
import sys

import numpy as np

from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import dataset_pb2 as pb

CHUNK = 4 << 20


def upload(stub, name, columns, array, robot="", sample_rate_hz=0.0):
    """Uploads a 2-D array: a header, then row-major little-endian f64 chunks. Returns DatasetInfo."""
    data = np.ascontiguousarray(array, dtype="<f8").tobytes()

    def requests():
        yield pb.UploadRequest(
            header=pb.UploadHeader(
                name=name,
                robot=robot,
                sample_rate_hz=sample_rate_hz,
                columns=[pb.Column(name=c) for c in columns],
            )
        )
        for start in range(0, len(data), CHUNK):
            yield pb.UploadRequest(data=data[start : start + CHUNK])

    return stub.Upload(requests())


def fk(q):
    """A 4-joint arm: base yaw, three pitch links of 0.5, 0.4 and 0.2 m."""
    a = q[:, 1]
    b = a + q[:, 2]
    c = b + q[:, 3]
    reach = 0.5 * np.cos(a) + 0.4 * np.cos(b) + 0.2 * np.cos(c)
    height = 0.5 * np.sin(a) + 0.4 * np.sin(b) + 0.2 * np.sin(c)
    return np.column_stack([np.cos(q[:, 0]) * reach, np.sin(q[:, 0]) * reach, height])


def matrix(a):
    """A 2-D array as a mantra.v1.Matrix (row-major little-endian f64)."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return apb.Matrix(rows=a.shape[0], cols=a.shape[1], data=a.tobytes())


def array(m):
    """A mantra.v1.Matrix as a 2-D array."""
    return np.frombuffer(m.data, dtype="<f8").reshape(m.rows, m.cols)


class Checks:
    """Counts passed checks; the first failure prints 'LABEL: N passed, 1 failed' and exits 1."""

    def __init__(self, label):
        self.label = label
        self.passed = 0

    def __call__(self, condition, what):
        if not condition:
            print(f"FAIL: {what}", file=sys.stderr)
            print(f"{self.label}: {self.passed} passed, 1 failed")
            sys.exit(1)
        self.passed += 1
        print(f"ok: {what}")

    def done(self):
        print(f"{self.label}: {self.passed} passed, 0 failed")
