#!/usr/bin/env python3
"""Writes the CSV files of docs/dataset-noise.md's examples (plain Python, seeded).

    python3 scripts/dataset_noise_demo.py OUT_DIR       # own.csv wrong.csv right.csv test.csv
    python3 scripts/dataset_noise_demo.py --rmse PRED.csv TEST.csv

A 3-joint arm (base yaw, two pitch links of 0.4 and 0.3 m on a 0.5 m offset), joints uniform
in [-1.5, 1.5] rad, end-effector noise N(0, 2 mm²): own.csv (1 500 rows of the arm),
wrong.csv (6 000 rows of the arm with its first two joints swapped: a wrong transfer),
right.csv (6 000 rows of the arm itself: a right transfer), test.csv (500 held-out rows).
With --rmse: the RMSE (mm) of a `mantra model predict` output against the true kinematics.
"""
import math
import random
import sys


def fk(q):
    reach = 0.5 + 0.4 * math.cos(q[1]) + 0.3 * math.cos(q[1] + q[2])
    return [
        math.cos(q[0]) * reach,
        math.sin(q[0]) * reach,
        0.4 * math.sin(q[1]) + 0.3 * math.sin(q[1] + q[2]),
    ]


def write(path, rows, f, seed):
    r = random.Random(seed)
    with open(path, "w") as out:
        out.write("q1,q2,q3,x,y,z\n")
        for _ in range(rows):
            q = [r.uniform(-1.5, 1.5) for _ in range(3)]
            p = [v + r.gauss(0, 0.002) for v in f(q)]
            out.write(",".join(f"{v:.6f}" for v in q + p) + "\n")


def rmse(pred_path, test_path):
    with open(pred_path) as p, open(test_path) as t:
        next(p), next(t)
        err = []
        for lp, lt in zip(p, t):
            mean = [float(v) for v in lp.split(",")[:3]]
            q = [float(v) for v in lt.split(",")[:3]]
            err += [(a - b) ** 2 for a, b in zip(mean, fk(q))]
    return 1000 * math.sqrt(sum(err) / len(err))


if __name__ == "__main__":
    if sys.argv[1] == "--rmse":
        print(f"held-out RMSE {rmse(sys.argv[2], sys.argv[3]):.2f} mm")
    else:
        out = sys.argv[1]
        write(f"{out}/own.csv", 1500, fk, 1)
        write(f"{out}/wrong.csv", 6000, lambda q: fk([q[1], q[0], q[2]]), 2)
        write(f"{out}/right.csv", 6000, fk, 3)
        write(f"{out}/test.csv", 500, fk, 4)
