#!/usr/bin/env python3
"""Pinocchio reference fixtures for mantra's robot core (src/robot).

Builds a URDF for each arm from the standard (Spong) DH table, A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i),
independently re-entered here from DESIGN.md section 4, and writes JSON fixtures with Pinocchio's
forward kinematics (every DH frame and the end effector), the 6xn end-effector Jacobian in
LOCAL_WORLD_ALIGNED (rows v then omega, world axes, at the end-effector point), RNEA and gravity
at 10 seeded random states per arm, plus reduced models (WAM first 4 joints, Master first 5) built
with pinocchio.buildReducedModel at the start postures.

DH -> URDF: URDF link i's frame is frame_{i-1} * Rz(q_i) (joint i rotates about z_{i-1});
joint i's origin is the previous link's fixed part F_{i-1} = Tz(d) Tx(a) Rx(alpha), i.e.
xyz = (a, 0, d), rpy = (alpha, 0, 0). So the DH frame i is F_i inside URDF link i; the inertial
(COM c and inertia about the COM, both given in DH frame i) goes to
origin xyz = (a, 0, d) + Rx(alpha) c, rpy = (alpha, 0, 0). Massless fixed child links dh_i mark
the DH frames; dh_n is the end effector.

If src/robot/fixtures/wam_record.json exists (written by
`cargo run --example robot_record_fixture`), also writes wam_record_pinocchio.json with
Pinocchio's RNEA of every recorded (q, dq, ddq).

Usage: python3 -m venv .venv && .venv/bin/pip install pin numpy
       .venv/bin/python scripts/robot_fixtures.py
"""
import json
import math
import os
import sys

import numpy as np
import pinocchio as pin

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "src", "robot", "fixtures")
P2 = math.pi / 2

# a, alpha, d, lower, upper, effort, mass, com, (Ixx, Ixy, Ixz, Iyy, Iyz, Izz)
WAM = [
    (0.0, -P2, 0.0, -2.6, 2.6, 25, 10.7677, (-0.00443, 0.12189, -0.00066),
     (0.13488033, -0.00213041, -0.00012485, 0.11328369, 0.00068555, 0.09046330)),
    (0.0, P2, 0.0, -2.0, 2.0, 20, 3.8749, (-0.00237, 0.03106, 0.01542),
     (0.02140958, 0.00027172, 0.00002461, 0.01377875, -0.00181920, 0.01558906)),
    (0.045, -P2, 0.55, -2.8, 2.8, 15, 1.8023, (-0.03826, 0.20751, 0.00003),
     (0.05911077, -0.00249612, 0.00000738, 0.00324550, -0.00001767, 0.05927043)),
    (-0.045, P2, 0.0, -0.9, 3.1, 15, 2.17266212, (0.00553408, 0.00006822, 0.11927695),
     (0.01067491, 0.00004503, -0.00135557, 0.01058659, -0.00011002, 0.00282036)),
    (0.0, -P2, 0.30, -4.76, 1.24, 5, 0.35655692, (0.00005483, 0.02886286, 0.00148493),
     (0.00037112, -8e-8, -3e-8, 0.00019434, -0.00001613, 0.00038209)),
    (0.0, P2, 0.0, -1.6, 1.6, 5, 0.40915886, (-0.00005923, -0.01686123, 0.02419052),
     (0.00054889, 1.9e-7, -1e-7, 0.00023846, -0.00004430, 0.00045133)),
    (0.0, 0.0, 0.06, -3.0, 3.0, 5, 0.07548270, (0.00014836, 0.00007252, -0.00335185),
     (0.00003911, 1.9e-7, 0.0, 0.00003877, 0.0, 0.00007614)),
]

# Master stand-in: a, alpha, d, limit, mass, effort
MASTER_DH = [
    (0.0, -P2, 0.36, 2.967, 5.76, 176),
    (0.0, P2, 0.0, 2.094, 6.35, 176),
    (0.0, P2, 0.42, 2.967, 3.5, 110),
    (0.0, -P2, 0.0, 2.094, 3.5, 110),
    (0.0, -P2, 0.40, 2.967, 3.5, 110),
    (0.0, P2, 0.0, 2.094, 1.8, 40),
    (0.0, -P2, 0.126, 3.054, 1.2, 40),
    (0.08, 0.0, 0.0, 1.5, 0.3, 5),
]
R_LINK = 0.05

WAM_START = [0.0, 0.1, 0.0, 1.9, 0.0, 1.1, 0.0]
MASTER_START = [0.0, 0.6, 0.0, -1.4, 0.0, 0.6, 0.0, 0.3]


def master_table():
    rows = []
    for a, al, d, lim, m, eff in MASTER_DH:
        seg = -np.array([a, d * math.sin(al), d * math.cos(al)])  # origin i-1 in frame i
        length = np.linalg.norm(seg)
        if length < 1e-12:
            s = 0.4 * m * R_LINK**2
            com, inertia = np.zeros(3), np.eye(3) * s
        else:
            u = seg / length
            ax = 0.5 * m * R_LINK**2
            tr = m * (3 * R_LINK**2 + length**2) / 12
            com, inertia = seg / 2, tr * np.eye(3) + (ax - tr) * np.outer(u, u)
        I6 = (inertia[0, 0], inertia[0, 1], inertia[0, 2], inertia[1, 1], inertia[1, 2], inertia[2, 2])
        rows.append((a, al, d, -lim, lim, eff, m, tuple(com), I6))
    return rows


def rx(al):
    c, s = math.cos(al), math.sin(al)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def F(x):
    return repr(float(x))


def urdf(name, table):
    out = [f'<robot name="{name}">', '  <link name="base"/>']
    parent, origin = "base", ((0, 0, 0), (0, 0, 0))
    for i, (a, al, d, lo, hi, eff, m, c, I) in enumerate(table, start=1):
        (x, y, z), (r, p, yw) = origin
        out.append(f'  <joint name="j{i}" type="revolute"><parent link="{parent}"/><child link="link{i}"/>'
                   f'<origin xyz="{F(x)} {F(y)} {F(z)}" rpy="{F(r)} {F(p)} {F(yw)}"/><axis xyz="0 0 1"/>'
                   f'<limit lower="{F(lo)}" upper="{F(hi)}" effort="{F(eff)}" velocity="10"/></joint>')
        cpos = np.array([a, 0.0, d]) + rx(al) @ np.array(c)
        out.append(f'  <link name="link{i}"><inertial><origin xyz="{F(cpos[0])} {F(cpos[1])} {F(cpos[2])}" rpy="{F(al)} 0 0"/>'
                   f'<mass value="{F(m)}"/><inertia ixx="{F(I[0])}" ixy="{F(I[1])}" ixz="{F(I[2])}" iyy="{F(I[3])}" iyz="{F(I[4])}" izz="{F(I[5])}"/>'
                   f'</inertial></link>')
        out.append(f'  <joint name="fix{i}" type="fixed"><parent link="link{i}"/><child link="dh{i}"/>'
                   f'<origin xyz="{F(a)} 0 {F(d)}" rpy="{F(al)} 0 0"/></joint>')
        out.append(f'  <link name="dh{i}"/>')
        parent, origin = f"link{i}", ((a, 0.0, d), (al, 0.0, 0.0))
    out.append("</robot>")
    return "\n".join(out)


def build(name, table):
    xml = urdf(name, table)
    with open(os.path.join(FIXTURES, f"{name}.urdf"), "w") as f:
        f.write(xml + "\n")
    model = pin.buildModelFromXML(xml)
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    return model, xml


def case(model, n_dh, q, v, a):
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    frames = []
    for i in range(1, n_dh + 1):
        fid = model.getFrameId(f"dh{i}")
        frames.append(data.oMf[fid].homogeneous.reshape(-1).tolist())
    ee = model.getFrameId(f"dh{n_dh}")
    J = pin.computeFrameJacobian(model, data, q, ee, pin.LOCAL_WORLD_ALIGNED)
    tau = pin.rnea(model, data, q, v, a)
    g = pin.computeGeneralizedGravity(model, data, q)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    return {
        "q": q.tolist(), "v": v.tolist(), "a": a.tolist(),
        "frames": frames, "ee": data.oMf[ee].translation.tolist(),
        "jacobian": J.tolist(), "tau": tau.tolist(), "gravity": g.tolist(),
        "mass_matrix": M.reshape(-1).tolist(),
    }


def cases(model, n_dh, rng, count=10):
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    out = []
    for _ in range(count):
        q = rng.uniform(lo, hi)
        v = rng.uniform(-1.5, 1.5, model.nv)
        a = rng.uniform(-3.0, 3.0, model.nv)
        out.append(case(model, n_dh, q, v, a))
    return out


def main():
    os.makedirs(FIXTURES, exist_ok=True)
    rng = np.random.default_rng(20261214)
    for name, table, start, k in [("wam", WAM, WAM_START, 4), ("master", master_table(), MASTER_START, 5)]:
        model, _ = build(name, table)
        n = model.nq
        full = cases(model, n, rng)
        zero = case(model, n, np.zeros(n), np.zeros(n), np.zeros(n))
        locked = [model.getJointId(f"j{i}") for i in range(k + 1, n + 1)]
        reduced = pin.buildReducedModel(model, locked, np.array(start))
        red = cases(reduced, n, rng)
        fx = {"arm": name, "dof": n, "pinocchio": pin.__version__, "zero_posture": zero, "cases": full,
              "subset": {"k": k, "lock": start, "cases": red}}
        with open(os.path.join(FIXTURES, f"{name}_pinocchio.json"), "w") as f:
            json.dump(fx, f, indent=None)
        print(f"{name}: g(0) = {np.round(zero['gravity'], 5)}")

    rec_path = os.path.join(FIXTURES, "wam_record.json")
    if os.path.exists(rec_path):
        rec = json.load(open(rec_path))
        cols, n = rec["columns"], 7
        model, _ = build("wam", WAM)
        data = model.createData()
        taus = []
        for row in rec["rows"]:
            q = np.array(row[1:1 + n]); v = np.array(row[1 + n:1 + 2 * n]); a = np.array(row[1 + 2 * n:1 + 3 * n])
            taus.append(pin.rnea(model, data, q, v, a).tolist())
        with open(os.path.join(FIXTURES, "wam_record_pinocchio.json"), "w") as f:
            json.dump({"tau": taus}, f)
        rec_tau = np.array([r[1 + 3 * n:1 + 4 * n] for r in rec["rows"]])
        print(f"wam_record: max |tau_rec - tau_pin| = {np.abs(rec_tau - np.array(taus)).max():.3e}")


if __name__ == "__main__":
    sys.exit(main())
