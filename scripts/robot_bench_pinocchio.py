#!/usr/bin/env python3
"""Time Pinocchio's rnea / aba / crba on the URDFs written by robot_fixtures.py (same arms as
examples/robot_bench.rs). Per-call ns from Python, so it includes the binding overhead.
Usage: .venv/bin/python scripts/robot_bench_pinocchio.py"""
import os
import time

import numpy as np
import pinocchio as pin

FIX = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src", "robot", "fixtures")


def per_call(f, xs, calls):
    for i in range(calls // 10):
        f(*xs[i % len(xs)])
    t0 = time.perf_counter()
    for i in range(calls):
        f(*xs[i % len(xs)])
    return (time.perf_counter() - t0) / calls * 1e9


for name in ["wam", "master"]:
    model = pin.buildModelFromUrdf(os.path.join(FIX, f"{name}.urdf"))
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    data = model.createData()
    rng = np.random.default_rng(0)
    xs = [(rng.uniform(-1, 1, model.nq), rng.uniform(-1, 1, model.nv), rng.uniform(-1, 1, model.nv)) for _ in range(64)]
    calls = 100_000
    rnea = per_call(lambda q, v, a: pin.rnea(model, data, q, v, a), xs, calls)
    aba = per_call(lambda q, v, a: pin.aba(model, data, q, v, a), xs, calls)
    crba = per_call(lambda q, v, a: pin.crba(model, data, q), xs, calls)
    # loop-free estimate of binding overhead: a trivial call
    nop = per_call(lambda q, v, a: pin.neutral(model), xs, calls)
    print(f"{name:>7} (n={model.nq}): rnea {rnea:6.0f} ns  crba {crba:6.0f} ns  aba {aba:6.0f} ns"
          f"  (pin.neutral as binding-overhead probe {nop:4.0f} ns)")
