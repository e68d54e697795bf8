"""ROS 2 bags written by the independent PyPI packages `mcap` and `mcap-ros2-support` (their
CDR serializer, zstd or no chunk compression) imported by `mantra dataset import`, and the
stored data sets (downloaded with `mantra dataset download`, whose CSV round-trips exactly)
compared to the bit with what was written: several joints, a reordered name list, --joints,
missing velocities with --derive, a PoseStamped end-effector topic interpolated onto the
joint stamps, refusals, and a truncated file that leaves nothing behind.

Run by tests/interop/run.sh (from .ci/run): --server HOST:PORT of a running server.
"""
import argparse
import csv
import json
import math
import os
import struct
import subprocess
import tempfile

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

from interop_common import Checks

check = Checks("mcap-reference")

HEADER_DEF = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

JOINT_STATE_DEF = (
    """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
"""
    + HEADER_DEF
)

POSE_STAMPED_DEF = (
    """std_msgs/Header header
geometry_msgs/Pose pose
"""
    + HEADER_DEF
    + """================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
)

BIN = os.environ.get("MANTRA_BIN", "target/release/mantra")


def bits(x):
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def stamp(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_bag(path, joint_msgs, poses=(), compression=CompressionType.ZSTD, chunk_size=8192):
    """joint_msgs: (ns, names, position, velocity, effort); poses: (ns, [x, y, z])."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_DEF)
        ps = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED_DEF)
        events = [(m[0], 0, m) for m in joint_msgs]
        events += [(ns, 1, (ns, p)) for ns, p in poses]
        events.sort(key=lambda e: (e[0], e[1]))
        for seq, (ns, kind, m) in enumerate(events):
            if kind == 0:
                _, names, p, v, e = m
                msg = {
                    "header": {"stamp": stamp(ns), "frame_id": "base_link"},
                    "name": list(names),
                    "position": [float(x) for x in p],
                    "velocity": [float(x) for x in v],
                    "effort": [float(x) for x in e],
                }
                w.write_message("/joint_states", js, msg, log_time=ns, publish_time=ns, sequence=seq)
            else:
                _, (x, y, z) = m
                msg = {
                    "header": {"stamp": stamp(ns), "frame_id": "world"},
                    "pose": {
                        "position": {"x": x, "y": y, "z": z},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                }
                w.write_message("/ee_pose", ps, msg, log_time=ns, publish_time=ns, sequence=seq)
        w.finish()


def mantra(server, *args):
    return subprocess.run(
        [BIN, *args, "--server", f"http://{server}"], capture_output=True, text=True
    )


def import_json(server, path, *extra):
    out = mantra(server, "dataset", "import", path, "--name", "py-bag", "--json", *extra)
    check(out.returncode == 0, f"import {os.path.basename(path)} {extra} succeeds: {out.stderr}")
    return json.loads(out.stdout)


def download(server, dataset_id, work):
    path = os.path.join(work, f"{dataset_id}.csv")
    out = mantra(server, "dataset", "download", dataset_id, "-o", path)
    check(out.returncode == 0, f"download {dataset_id}: {out.stderr}")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [[float(v) for v in row] for row in rows[1:]]


def dataset_count(server):
    out = mantra(server, "dataset", "list", "--json")
    return len(json.loads(out.stdout)["datasets"])


def same_bits(got, want):
    return len(got) == len(want) and all(bits(a) == bits(b) for a, b in zip(got, want))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True, help="HOST:PORT")
    args = parser.parse_args()
    server = args.server
    work = tempfile.mkdtemp(prefix="mantra-mcap-")
    before = dataset_count(server)

    rng = np.random.default_rng(31)
    joints = ["j1_shoulder", "j2_elbow", "j3_wrist", "j4_tool"]
    n = 600
    ns0 = 1_712_345_678 * 1_000_000_000 + 999_999_000
    stamps = [ns0 + k * 10_000_000 + int(rng.integers(0, 1000)) for k in range(n)]
    values = rng.standard_normal((n, 3, 4)) * np.array([1.0, 10.0, 100.0])[None, :, None]
    values[5, 0, 1] = -0.0
    values[6, 1, 2] = 5e-324
    values[7, 2, 3] = 1.5e300
    msgs = []
    for k in range(n):
        order = [0, 1, 2, 3] if k < 250 else [3, 1, 0, 2]  # reordered from message 250
        names = [joints[j] for j in order]
        p, v, e = ([float(values[k, f, j]) for j in order] for f in range(3))
        msgs.append((stamps[k], names, p, v, e))

    # Poses at 40 Hz from message 100's stamp to message 500's.
    pose_stamps = list(range(stamps[100], stamps[500], 25_000_000)) + [stamps[500]]
    poses = [(ns, [math.sin(i / 9.0), math.cos(i / 7.0), 0.3 + i * 1e-3]) for i, ns in enumerate(pose_stamps)]

    expected_t = [(s - stamps[0]) / 1e9 for s in stamps]
    for compression in (CompressionType.ZSTD, CompressionType.NONE):
        path = os.path.join(work, f"arm-{compression.name.lower()}.mcap")
        write_bag(path, msgs, poses, compression=compression)
        info = import_json(server, path, "--robot", "wam")
        check(info["rows"] == n and info["cols"] == 13, f"{compression.name}: shape {info['rows']} x {info['cols']}")
        check(info["import"]["joints"] == joints, f"joints in the first message's order: {info['import']['joints']}")
        check(info["import"]["start_stamp_ns"] == stamps[0], "the start stamp is message 0's")
        check(
            info["import"]["start_stamp"] == {"sec": stamps[0] // 10**9, "nanosec": stamps[0] % 10**9},
            f"start stamp {info['import']['start_stamp']}",
        )
        names, rows = download(server, info["id"], work)
        want_names = ["t"] + [f"{p}{i}" for p in ("q", "dq", "tau") for i in range(1, 5)]
        check(names == want_names, f"columns {names}")
        check(same_bits([r[0] for r in rows], expected_t), "t = (ns - ns0) / 1e9 to the bit")
        flat_got = [x for r in rows for x in r[1:]]
        flat_want = [float(values[k, f, j]) for k in range(n) for f in range(3) for j in range(4)]
        check(same_bits(flat_got, flat_want), f"{compression.name}: every value to the bit, mapped by name")

    path = os.path.join(work, "arm-zstd.mcap")
    info = import_json(server, path, "--joints", "j3_wrist,j1_shoulder")
    names, rows = download(server, info["id"], work)
    check(names == ["t", "q1", "q2", "dq1", "dq2", "tau1", "tau2"], f"--joints columns {names}")
    flat_want = [float(values[k, f, j]) for k in range(n) for f in range(3) for j in (2, 0)]
    check(same_bits([x for r in rows for x in r[1:]], flat_want), "--joints picks and orders by name")

    # The end-effector topic: linear interpolation in integer nanoseconds.
    info = import_json(server, path, "--ee-topic", "/ee_pose")
    ee = info["import"]["end_effector"]
    check(ee["messages"] == len(poses), f"{ee['messages']} poses")
    check(ee["dropped_before"] == 100 and ee["dropped_after"] == n - 501, f"dropped {ee}")
    names, rows = download(server, info["id"], work)
    check(names[-3:] == ["x", "y", "z"] and len(rows) == 401, f"ee columns {names}, {len(rows)} rows")
    got, want = [], []
    for r, k in zip(rows, range(100, 501)):
        t = stamps[k]
        i = max(i for i, s in enumerate(pose_stamps) if s <= t)
        if pose_stamps[i] == t:
            p = poses[i][1]
        else:
            a, b = pose_stamps[i], pose_stamps[i + 1]
            w = (t - a) / (b - a)
            p = [pa + w * (pb - pa) for pa, pb in zip(poses[i][1], poses[i + 1][1])]
        got += r[-3:]
        want += p
        got.append(r[0])
        want.append((t - stamps[100]) / 1e9)
    check(same_bits(got, want), "x, y, z interpolated to the bit; t from the first kept row")

    # No velocities: --derive adds dq and ddq (interpolating spline), positions kept.
    m = 300
    smooth = [(10**9 * 50 + k * 4_000_000, ["a", "b"], [math.sin(k * 0.004), math.cos(k * 0.008)], [], [0.5, -0.5]) for k in range(m)]
    path = os.path.join(work, "novel.mcap")
    write_bag(path, smooth)
    count = dataset_count(server)
    info = import_json(server, path, "--derive", "--smoothing", "none")
    check(dataset_count(server) == count + 1, "--derive stores one data set")
    names, rows = download(server, info["id"], work)
    check(names == ["t", "q1", "q2", "tau1", "tau2", "dq1", "dq2", "ddq1", "ddq2"], f"derived columns {names}")
    check(same_bits([r[1] for r in rows], [s[2][0] for s in smooth]), "recorded positions kept to the bit")
    inner = rows[10:-10]
    err = max(max(abs(r[5] - math.cos(r[0])), abs(r[6] + 2 * math.sin(2 * r[0]))) for r in inner)
    check(err < 1e-5, f"dq matches the analytic derivative ({err:.2e})")

    # Refusals leave nothing behind.
    count = dataset_count(server)
    bad = list(smooth)
    bad[40] = (bad[40][0], ["a", "b"], [1.0], [], [0.5, -0.5])
    path = os.path.join(work, "bad.mcap")
    write_bag(path, bad)
    out = mantra(server, "dataset", "import", path, "--name", "bad")
    check(
        out.returncode != 0 and "/joint_states message 40: position has 1 values for 2 joint names" in out.stderr,
        f"a short position array is refused: {out.stderr}",
    )
    out = mantra(server, "dataset", "import", path, "--name", "bad", "--topic", "/nope")
    check(
        out.returncode != 0
        and "its topics: /joint_states (sensor_msgs/msg/JointState)" in out.stderr,
        f"an absent topic lists the topics: {out.stderr}",
    )
    with open(os.path.join(work, "arm-zstd.mcap"), "rb") as f:
        whole = f.read()
    path = os.path.join(work, "cut.mcap")
    with open(path, "wb") as f:
        f.write(whole[: len(whole) * 6 // 10])
    out = mantra(server, "dataset", "import", path, "--name", "cut")
    check(out.returncode != 0 and "not a readable MCAP file" in out.stderr, f"a truncated file is refused: {out.stderr}")
    check(dataset_count(server) == count, "refusals store nothing")
    check(dataset_count(server) > before, "the imports are listed")
    check.done()


if __name__ == "__main__":
    main()
