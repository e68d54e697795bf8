"""A Python control loop on a Learn stream, in lockstep: send one sample plus one query, wait
for the answer, repeat. Run by `cargo bench --bench model_service` when MANTRA_BENCH_PYTHON
and MANTRA_BENCH_STUBS are set; prints `p50=…`, `p99=…`, `p999=…`, `max=…` in microseconds.
"""
import argparse
import queue
import sys
import time

import grpc
import numpy as np

from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import model_pb2 as mpb
from mantra.v1 import model_pb2_grpc as mpb_grpc


def matrix(a):
    a = np.ascontiguousarray(np.atleast_2d(a), dtype="<f8")
    return apb.Matrix(rows=a.shape[0], cols=a.shape[1], data=a.tobytes())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True)
    parser.add_argument("--model", required=True)
    parser.add_argument("--steps", type=int, default=5000)
    args = parser.parse_args()
    # The request iterator runs on grpc's thread: each step hands the GIL to it and back, and
    # at the default 5 ms switch interval a step can wait for a thread that holds it.
    sys.setswitchinterval(1e-4)
    stub = mpb_grpc.ModelServiceStub(grpc.insecure_channel(args.server))
    info = stub.Get(mpb.GetModelRequest(id=args.model))
    rng = np.random.default_rng(0)
    # Small excursions about the training data's centre: the loop's samples.
    q = 0.1 * rng.standard_normal((args.steps + 1, len(info.inputs)))
    x = rng.standard_normal((args.steps + 1, len(info.outputs)))
    outbox = queue.Queue()

    def requests():
        while True:
            m = outbox.get()
            if m is None:
                return
            yield m

    def message(i):
        return mpb.LearnRequest(
            model_id=args.model if i == 0 else "",
            inputs=matrix(q[i]),
            outputs=matrix(x[i]),
            query=matrix(q[i + 1]),
        )

    outbox.put(message(0))
    responses = stub.Learn(requests())
    next(responses)
    times = []
    for i in range(1, args.steps):
        t = time.perf_counter()
        outbox.put(message(i))
        next(responses)
        times.append(time.perf_counter() - t)
    outbox.put(None)
    for _ in responses:
        pass
    times = np.sort(np.array(times[len(times) // 10 :])) * 1e6
    print(f"p50={np.percentile(times, 50):.1f}")
    print(f"p99={np.percentile(times, 99):.1f}")
    print(f"p999={np.percentile(times, 99.9):.1f}")
    print(f"max={times[-1]:.1f}")


if __name__ == "__main__":
    main()
