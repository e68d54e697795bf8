#!/usr/bin/env python3
"""The mantra image run for real with podman: its lifecycle, and three replicas as containers.

Run by docker/test-image.sh (which installs podman, builds the images and skips where podman
cannot run a container); by hand, after docker/build-image.sh:

    CONTAINERS_CONF=target/container-cache/containers.conf \
        python3 docker/test_image.py [--binary target/release/mantra] [--only NAME ...]

Every test is a real `podman run` of localhost/mantra:latest, configured only by environment
variables, with real published ports on the host's loopback and real named volumes. The
client is the mantra CLI on the host (a real gRPC client). Tests:

- start: the server runs as uid 10001; a host client uploads a CSV, downloads it bit-exactly
  and trains a model through the published port; the image's HEALTHCHECK (`mantra health`
  inside the container) passes; /metrics answers on its published port.
- persistence: `podman stop` and `podman rm`, a new container on the same volume: the data set
  is still there, bit-exact.
- drain: `podman stop` during a 1M-row upload exits 0 within the grace period; on the next
  start the data set is whole (all rows) or absent.
- bad-config: an unwritable /data, MANTRA_DB=bogus://x, a missing token file: the container
  exits non-zero with one `error:` line on stderr naming the cause.
- limits: under --memory 512m --cpus 1, a 1M-row upload and a model fit on it succeed.
- replicas: PostgreSQL (Debian's package) and three mantra containers on a podman network,
  each with its own address; the client spreads calls over the three (client-side round
  robin: Envoy is not in Debian). Jobs run while one replica is killed (`podman kill`) and
  another is cut off (`podman network disconnect`, then connect). Every job finishes exactly
  once (the job_attempts audit of tests/replicas.rs, read with psql); the Learn lease of the
  killed replica's stream moves to another replica once it expires; the cut-off replica stops
  its job, and gives up its Learn stream's model, before the leases expire (its log says so),
  and another replica takes the model only after the expiry.

Each container that a compose file describes is compared with it while it runs (`podman
inspect`): environment, volume, ports, health check and stop grace (see compose_check).
Ends with "N passed, M failed".
"""

import argparse
import csv
import json
import os
import random
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from check_replicas_config import interpolate, load  # noqa: E402  (the block-YAML reader)

IMAGE = "localhost/mantra:latest"
PG_IMAGE = "localhost/mantra-postgres:15"
PREFIX = f"mantra-test-{os.getpid()}"
# What the tests set beyond what the compose files say, and why: shorter leases and one
# worker per replica make the replica test quick and its jobs easy to follow; JSON logs carry
# the timestamps the lease check reads.
TEST_ONLY_ENV = {"MANTRA_JOB_LEASE", "MANTRA_JOB_WORKERS", "MANTRA_LOG_FORMAT"}
JOB_LEASE_S = 4
GRACE_S = 30  # compose's stop_grace_period; the server's own MANTRA_SHUTDOWN_GRACE is 15 s

BINARY = None
WORK = None
created = {"containers": [], "volumes": [], "networks": []}
background = []


class Failed(Exception):
    pass


def need(ok, message):
    """Fails the test with message (a string, or a function making it) unless ok."""
    if not ok:
        raise Failed(message() if callable(message) else message)


def log(message):
    print(f"  {message}", flush=True)


def run(argv, check=True, timeout=300, **kw):
    p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)
    if check and p.returncode != 0:
        raise Failed(f"{' '.join(argv)} exited {p.returncode}:\n{p.stdout}\n{p.stderr}")
    return p


def podman(*args, **kw):
    return run(["podman", *args], **kw)


def cli(server, *args, check=True, timeout=300):
    """The mantra CLI on the host against http://127.0.0.1:PORT, --json; returns the JSON."""
    argv = [BINARY, args[0], "--json", "--server", server, *args[1:]]
    p = run(argv, check=check, timeout=timeout)
    return json.loads(p.stdout) if p.returncode == 0 and p.stdout.strip() else p


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def volume():
    name = f"{PREFIX}-v{len(created['volumes'])}"
    podman("volume", "create", name)
    created["volumes"].append(name)
    return name


def start_container(name, env=None, volumes=(), ports=(), extra=(), image=IMAGE, wait=True):
    """podman run -d; ports are (host_port, container_port) on 127.0.0.1. Returns the name."""
    argv = ["run", "-d", "--name", name, f"--stop-timeout={GRACE_S}"]
    for k, v in (env or {}).items():
        argv += ["-e", f"{k}={v}"]
    for v in volumes:
        argv += ["-v", v]
    for host, container in ports:
        argv += ["-p", f"127.0.0.1:{host}:{container}"]
    podman(*argv, *extra, image)
    created["containers"].append(name)
    return name


def wait_serving(server, name, seconds=30):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if run([BINARY, "health", "--server", server], check=False, timeout=10).returncode == 0:
            return
        state = podman("inspect", "--format", "{{.State.Status}}", name).stdout.strip()
        need(state == "running", lambda: f"{name} is {state}; log:\n{logs(name)}")
        time.sleep(0.2)
    raise Failed(f"{server} never SERVING; log of {name}:\n{logs(name)}")


def logs(name):
    p = podman("logs", name, check=False)
    return p.stdout + p.stderr


def stop(name, timeout=GRACE_S):
    started = time.time()
    podman("stop", "--time", str(timeout), name, timeout=timeout + 30)
    took = time.time() - started
    code = int(podman("inspect", "--format", "{{.State.ExitCode}}", name).stdout)
    return code, took


def remove(name):
    podman("rm", "-f", "-v", name, check=False)  # -v: and its anonymous volumes
    if name in created["containers"]:
        created["containers"].remove(name)


def write_csv(path, rows, seed, awkward=True):
    """t, q1..q3, x, y, z: shortest round-trip decimal text of doubles. With awkward, some
    values are extreme (tiny, huge, negative zero, subnormal) to test bit-exactness."""
    rng = random.Random(seed)
    special = [5e-324, -0.0, 1.7976931348623157e308, 2.2250738585072014e-308, 1e-300, 0.1]
    with open(path, "w") as f:
        f.write("t,q1,q2,q3,x,y,z\n")
        for i in range(rows):
            q = [rng.uniform(-2.5, 2.5) for _ in range(3)]
            x = [sum(a * b for a, b in zip(q, w)) + rng.gauss(0, 0.01)
                 for w in ((0.3, -0.2, 0.1), (0.1, 0.4, -0.3), (-0.2, 0.1, 0.5))]
            row = [i * 0.002] + q + x
            if awkward and i % 97 == 5:
                row[1 + i % 6] = special[(i // 97) % len(special)]
            f.write(",".join(repr(v) for v in row) + "\n")


def write_big_csv(path, rows, seed):
    """A 1M-row CSV quickly: t, q1..q3, x, y, z with 6 significant digits."""
    rng = random.Random(seed)
    with open(path, "w") as f:
        f.write("t,q1,q2,q3,x,y,z\n")
        chunk = []
        for i in range(rows):
            q1, q2, q3 = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-2, 2)
            chunk.append(f"{i * 0.002:.3f},{q1:.6f},{q2:.6f},{q3:.6f},"
                         f"{0.3 * q1 - 0.2 * q2:.6f},{0.4 * q2 + 0.1 * q3:.6f},{0.5 * q3:.6f}\n")
            if len(chunk) == 50_000:
                f.write("".join(chunk))
                chunk = []
        f.write("".join(chunk))


def bits_of(path):
    """Header and every value's IEEE-754 bits, row by row."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [[struct.pack("<d", float(v)) for v in row] for row in rows[1:]]


def same_bits(a, b):
    ha, va = bits_of(a)
    hb, vb = bits_of(b)
    need(ha == hb, f"headers differ: {ha} != {hb}")
    need(len(va) == len(vb), f"{len(va)} rows uploaded, {len(vb)} downloaded")
    for i, (ra, rb) in enumerate(zip(va, vb)):
        need(ra == rb, f"row {i} differs: {ra} != {rb}")
    return len(va), open(a, "rb").read() == open(b, "rb").read()


def hyper_file(dims):
    path = os.path.join(WORK, f"hyper{dims}.json")
    with open(path, "w") as f:
        json.dump({"length_scales": [1.0] * dims, "signal_variance": 1.0,
                   "noise_variance": 0.01}, f)
    return path


# --- compose: what the compose files say a container is, compared with what ran ------------

def compose_service(file, service):
    return load(os.path.join(HERE, file))["services"][service]


def duration_ns(text):
    m = re.fullmatch(r"(\d+)(ms|s|m)", str(text))
    need(m, f"cannot read the duration {text!r}")
    return int(m.group(1)) * {"ms": 10**6, "s": 10**9, "m": 60 * 10**9}[m.group(2)]


def compose_test(hc):
    """A compose healthcheck's test as the container gets it: compose turns $$ into $."""
    return [t.replace("$$", "$") for t in hc["test"]]


def compose_check(file, service, container, image_health=None, extra_ports=()):
    """Compares a running container (podman inspect) with its compose service: the same
    environment (compose's, interpolated, plus the image's and TEST_ONLY_ENV, nothing else),
    a named volume at each compose volume's path, the compose ports' container ports (the
    host ports are free ones here; the host address is compared), the health check (compose's,
    or the image's HEALTHCHECK where compose gives none) and the stop grace."""
    s = compose_service(file, service)
    info = json.loads(podman("inspect", container).stdout)[0]
    env = dict(e.split("=", 1) for e in info["Config"]["Env"])
    image_env = {}
    image_info = json.loads(podman("image", "inspect", IMAGE if "build" in s else PG_IMAGE).stdout)[0]
    for e in image_info["Config"].get("Env", []):
        k, v = e.split("=", 1)
        image_env[k] = v
    want = {k: interpolate(str(v)) for k, v in (s.get("environment") or {}).items()}
    for k, v in want.items():
        need(env.get(k) == v, f"{service}: {k}={env.get(k)!r} ran, compose says {v!r}")
    extra = set(env) - set(want) - set(image_env) - TEST_ONLY_ENV - {"HOSTNAME", "container", "TERM", "HOME"}
    need(not extra, f"{service}: ran with variables compose does not set: {sorted(extra)}")

    mounts = {m["Destination"]: m for m in info["Mounts"]}
    for v in s.get("volumes") or []:
        source, target = v.split(":")[:2]
        if source.startswith("."):
            continue  # a file of the repository (none of the tested services has one)
        m = mounts.get(target)
        need(m is not None and m["Type"] == "volume", f"{service}: no named volume at {target}")

    ports = info["HostConfig"].get("PortBindings") or {}
    ran = sorted((k.split("/")[0], b[0]["HostIp"] or "0.0.0.0") for k, b in ports.items() if b)
    said = []
    for p in s.get("ports") or []:
        parts = str(p).split(":")
        said.append((parts[-1].split("/")[0], parts[0] if len(parts) == 3 else "0.0.0.0"))
    # The tests publish on the host's loopback only; compose.yaml's "H:C" means every address.
    ran_ports = sorted(c for c, _ in ran if c not in extra_ports)
    need(ran_ports == sorted(c for c, _ in said),
         f"{service}: published container ports {ran_ports}, compose says {sorted(said)}")
    for c, host in said:
        if host != "0.0.0.0":
            need((c, host) in ran, f"{service}: port {c} on {host} in compose, ran {ran}")

    health = (info["Config"].get("Healthcheck") or {})
    hc = s.get("healthcheck")
    if hc:
        need(health.get("Test") == compose_test(hc), f"{service}: health check {health.get('Test')} ran, compose says {hc['test']}")
        for key, field in (("interval", "Interval"), ("timeout", "Timeout"), ("start_period", "StartPeriod")):
            if key in hc:
                need(health.get(field) == duration_ns(hc[key]), f"{service}: health {key} {health.get(field)} ns ran, compose says {hc[key]}")
        if "retries" in hc:
            need(health.get("Retries") == hc["retries"], f"{service}: health retries differ")
    else:
        need(health.get("Test") == image_health, f"{service}: health check {health.get('Test')} ran, the image says {image_health}")
    if "stop_grace_period" in s:
        grace = duration_ns(s["stop_grace_period"]) // 10**9
        need(info["Config"].get("StopTimeout") == grace, f"{service}: stop timeout {info['Config'].get('StopTimeout')} ran, compose says {grace}")
    return f"{file} {service}: environment, volumes, ports, health check and stop grace as ran"


def image_healthcheck():
    info = json.loads(podman("image", "inspect", IMAGE).stdout)[0]
    return (info.get("Healthcheck") or {}).get("Test")


# --- the tests ---------------------------------------------------------------------------

state = {}


def compose_env(file, service):
    return {k: interpolate(str(v)) for k, v in (compose_service(file, service).get("environment") or {}).items()}


def single_node(name, vol, extra_env=None, extra=()):
    """One node as compose.yaml runs it: its environment, its volume at /data, its ports."""
    grpc, metrics = free_port(), free_port()
    env = compose_env("compose.yaml", "mantra")
    env.update(extra_env or {})
    start_container(name, env=env, volumes=[f"{vol}:/data"],
                    ports=[(grpc, 50051), (metrics, 9464)], extra=extra)
    server = f"http://127.0.0.1:{grpc}"
    wait_serving(server, name)
    return server, metrics


def test_start():
    vol = volume()
    name = f"{PREFIX}-start"
    server, metrics = single_node(name, vol)
    status = podman("exec", name, "cat", "/proc/1/status").stdout
    uid = re.search(r"^Uid:\s+(\d+)", status, re.M).group(1)
    need(uid == "10001", f"the server runs as uid {uid}")
    cmd = json.loads(podman("inspect", "--format", "{{json .Config.Cmd}}", name).stdout)
    need(cmd == ["serve"], f"the container's command is {cmd}, not the image's")
    log(f"server runs as uid {uid}, command {cmd}, configured by environment only")
    need(podman("exec", name, "mantra", "health", check=False).returncode == 0,
         "mantra health inside the container failed")
    hc = podman("healthcheck", "run", name, check=False)
    need(hc.returncode == 0, f"the image's HEALTHCHECK failed: {hc.stdout}{hc.stderr}")
    log(f"HEALTHCHECK {image_healthcheck()} inside: healthy")
    body = urllib.request.urlopen(f"http://127.0.0.1:{metrics}/metrics", timeout=5).read().decode()
    need("mantra" in body, "no mantra metrics on the published metrics port")

    src = os.path.join(WORK, "start.csv")
    write_csv(src, 3000, seed=1)
    up = cli(server, "dataset", "upload", src, "--name", "start")
    ds = up["id"]
    out = os.path.join(WORK, "start.down.csv")
    cli(server, "dataset", "download", ds, "--output", out)
    rows, same_bytes = same_bits(src, out)
    log(f"uploaded {ds} ({rows} rows, {os.path.getsize(src)} bytes) through 127.0.0.1; downloaded "
        f"bit-exact (every value's bits equal; the CSV bytes {'equal' if same_bytes else 'differ only in formatting'})")
    clean = os.path.join(WORK, "fit.csv")
    write_csv(clean, 3000, seed=3, awkward=False)
    fit_ds = cli(server, "dataset", "upload", clean, "--name", "fit")["id"]
    model = cli(server, "model", "train", "--dataset", fit_ds, "--inputs", "q1,q2,q3",
                "--outputs", "x,y,z", "--hyper", hyper_file(3), "--capacity", "50")
    need(model["id"].startswith("gp_"), f"{model}")
    log(f"model fit: {model['id']} train_nmse {model.get('train_nmse')}")
    text = logs(name)
    need("\x1b[" not in text, "the log holds ANSI colour codes")
    log(compose_check("compose.yaml", "mantra", name, image_healthcheck()))
    state.update(volume=vol, container=name, dataset=ds, csv=src)


def test_persistence():
    need("container" in state, "needs the start test")
    name, vol, ds = state["container"], state["volume"], state["dataset"]
    code, took = stop(name)
    need(code == 0, f"podman stop: exit code {code}")
    remove(name)
    log(f"podman stop: exit 0 in {took:.1f} s; podman rm")
    name = f"{PREFIX}-persist"
    server, _ = single_node(name, vol)
    listed = cli(server, "dataset", "list")
    ids = [d["id"] for d in listed["datasets"]]
    need(ds in ids, f"{ds} is gone after a new container on the volume: {ids}")
    out = os.path.join(WORK, "persist.down.csv")
    cli(server, "dataset", "download", ds, "--output", out)
    rows, _ = same_bits(state["csv"], out)
    log(f"new container on volume {vol}: {ds} still there, {rows} rows bit-exact")
    state["container"] = name
    state["server"] = server


def big_csv():
    path = os.path.join(WORK, "big.csv")
    if not os.path.exists(path):
        started = time.time()
        write_big_csv(path, 1_000_000, seed=2)
        log(f"wrote a 1M-row CSV ({os.path.getsize(path) / 1e6:.0f} MB) in {time.time() - started:.1f} s")
    return path


class Gate:
    """A TCP relay on the host's loopback in front of a published port, whose client-to-server
    direction can be paused: the test decides when an upload is in flight, like a slow or
    stalled network link would. Counts the bytes it let through to the server."""

    def __init__(self, port):
        self.target = port
        self.open = threading.Event()
        self.open.set()
        self.sent = 0
        self.sockets = []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self.accept, daemon=True).start()

    def accept(self):
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            server = socket.create_connection(("127.0.0.1", self.target))
            self.sockets += [client, server]
            threading.Thread(target=self.pump, args=(client, server, True), daemon=True).start()
            threading.Thread(target=self.pump, args=(server, client, False), daemon=True).start()

    def pump(self, src, dst, gated):
        try:
            while True:
                data = src.recv(1 << 16)
                if not data:
                    break
                if gated:
                    self.open.wait()
                    self.sent += len(data)
                dst.sendall(data)
        except OSError:
            pass
        for sock in (src, dst):
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self):
        """Resets every connection, as the kernel does for a server process that exits with
        data unread. (A relay that only shut its sockets down would leave the client waiting
        for a window to write into: it does not notice the end while its writes are stalled.)"""
        self.listener.close()
        for sock in self.sockets:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                sock.close()
            except OSError:
                pass


def drain_case(name, port, finish):
    """Uploads the 1M-row CSV (about 56 MB of values) through a Gate: once 25 MB are through,
    the gate holds the rest and the container is `podman stop`ped; then (finish) the rest
    goes through at once, or (not finish) only after the server has gone. Returns the stop's
    exit code and time and the client's exit code and last error line."""
    gate = Gate(port)
    upload = subprocess.Popen([BINARY, "dataset", "--json", "--server", f"http://127.0.0.1:{gate.port}",
                               "upload", big_csv(), "--name", f"drained-{finish}"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    background.append(upload)
    wait_for("25 MB of the upload sent", lambda: gate.sent > 25_000_000 or upload.poll() is not None, 60, 0.01)
    gate.open.clear()
    if upload.poll() is not None:
        raise Failed(f"the client ended before the stop: {upload.communicate()}")
    held_at = gate.sent
    started = time.time()
    stopping = subprocess.Popen(["podman", "stop", "--time", str(GRACE_S), name],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)  # SIGTERM has arrived: health NOT_SERVING, the upload in flight
    if finish:
        gate.open.set()
    stopping.wait(timeout=GRACE_S + 30)
    if not finish:
        gate.close()  # the server has gone: its connection is reset
        gate.open.set()
    took = time.time() - started
    need(stopping.returncode == 0, f"podman stop failed: {stopping.stderr.read()}")
    out, err = upload.communicate(timeout=60)
    gate.close()
    code = int(podman("inspect", "--format", "{{.State.ExitCode}}", name).stdout)
    error = err.strip().splitlines()[-1] if err.strip() else ""
    return code, took, upload.returncode, error, held_at


def test_drain():
    need("container" in state, "needs the persistence test")
    name, vol, server = state["container"], state["volume"], state["server"]
    for finish in (True, False):
        port = int(server.rsplit(":", 1)[1])
        code, took, client, error, held = drain_case(name, port, finish)
        need(code == 0, lambda: f"podman stop during an upload: exit code {code}; log:\n{logs(name)[-2000:]}")
        need(took < GRACE_S, f"the stop took {took:.1f} s, past podman's {GRACE_S} s")
        what = "the rest sent at once" if finish else "the rest held back"
        log(f"podman stop with {held / 1e6:.0f} MB of a 1M-row upload sent, {what}: the container exits 0 in "
            f"{took:.1f} s; the client {'finished' if client == 0 else 'failed: ' + error}")
        if finish:
            need(client == 0, lambda: f"the upload in flight did not finish within the grace: "
                                      f"{error}; log:\n{logs(name)[-1500:]}")
        remove(name)
        name = f"{PREFIX}-drained-{finish}"
        server, _ = single_node(name, vol)
        found = [d for d in cli(server, "dataset", "list")["datasets"] if d["name"] == f"drained-{finish}"]
        need(len(found) <= 1, f"{found}")
        if client == 0:
            need(len(found) == 1, f"the client's upload finished, but the data set is {found}")
        if found:
            shown = cli(server, "dataset", "show", found[0]["id"])
            need(shown["rows"] == 1_000_000, f"a partial data set survived the stop: {shown['rows']} rows")
            log(f"next container on the volume: the data set is whole ({shown['rows']} rows)")
        else:
            log("next container on the volume: the data set is absent (the partial upload was removed)")
    state["container"] = name


def test_bad_config():
    ro = tempfile.mkdtemp(prefix="mantra-ro-", dir=WORK)
    os.chmod(ro, 0o755)  # root's: uid 10001 cannot write it
    cases = [
        ("unwritable /data", {}, ["-v", f"{ro}:/data"], "cannot write the database directory /data"),
        ("MANTRA_DB=bogus://x", {"MANTRA_DB": "bogus://x"}, [], "bogus://x"),
        ("missing token file", {"MANTRA_AUTH_TOKENS": "/nonexistent"}, [], "/nonexistent"),
    ]
    for i, (what, env, extra, names) in enumerate(cases):
        name = f"{PREFIX}-bad{i}"
        start_container(name, env=env, extra=extra)
        started = time.time()
        code = int(podman("wait", name, timeout=60).stdout.strip())
        took = time.time() - started
        p = podman("logs", name)
        errors = [l for l in p.stderr.splitlines() if l.startswith("error:")]
        need(code != 0, f"{what}: exit code 0")
        need(len(errors) == 1 and p.stderr.rstrip().splitlines()[-1] == errors[0],
             f"{what}: want one error line, last on stderr:\n{p.stderr}")
        need(names in errors[0], f"{what}: the error does not name {names}: {errors[0]}")
        need("panicked" not in p.stderr, f"{what}: a panic:\n{p.stderr}")
        log(f"{what}: exit {code} after {took:.1f} s; stderr: {errors[0]}")
        remove(name)


def test_limits():
    vol = volume()
    name = f"{PREFIX}-limits"
    server, _ = single_node(name, vol, extra=["--memory", "512m", "--cpus", "1"])
    host = json.loads(podman("inspect", name).stdout)[0]["HostConfig"]
    need(host["Memory"] == 512 * 2**20 and host["NanoCpus"] == 10**9, f"limits not set: {host['Memory']} {host['NanoCpus']}")
    path = big_csv()
    started = time.time()
    up = cli(server, "dataset", "upload", path, "--name", "big", timeout=600)
    up_s = time.time() - started
    shown = cli(server, "dataset", "show", up["id"])
    need(shown["rows"] == 1_000_000, f"{shown['rows']} rows stored")
    started = time.time()
    model = cli(server, "model", "train", "--dataset", up["id"], "--inputs", "q1,q2,q3",
                "--outputs", "x,y,z", "--hyper", hyper_file(3), "--capacity", "100", timeout=600)
    fit_s = time.time() - started
    info = json.loads(podman("inspect", name).stdout)[0]["State"]
    need(info["Status"] == "running" and not info["OOMKilled"], f"{info}")
    peak = podman("exec", name, "cat", "/sys/fs/cgroup/memory/memory.max_usage_in_bytes", check=False).stdout.strip()
    peak = f"{int(peak) / 2**20:.0f} MiB" if peak.isdigit() else "unknown"
    log(f"--memory 512m --cpus 1: 1M-row upload in {up_s:.1f} s, model fit on it ({model['id']}, "
        f"{model.get('basis_vectors')} basis vectors) in {fit_s:.1f} s; peak memory {peak}, not OOM-killed")


def psql(pg, sql):
    p = podman("exec", pg, "psql", "-h", "/tmp", "-U", "mantra", "-d", "mantra", "-tAX",
               "-F", "|", "-c", sql)
    return [line.split("|") for line in p.stdout.splitlines() if line]


def replica_id(name):
    m = re.search(r'"replica":"(srv_[0-9a-f]{16})"', logs(name))
    need(m, f"{name} logged no replica id")
    return m.group(1)


def learn(server, model, seconds):
    """A Learn stream through the CLI: the simulated WAM controlled by the served model,
    teaching it every tick (`sim record --controller model --learn on`)."""
    return [BINARY, "sim", "--json", "--server", server, "record", "--arm", "wam", "--task", "trefoil",
            "--duration", str(seconds), "--controller", "model", "--model", model, "--learn", "on",
            "--output", os.path.join(WORK, f"learn-{time.time()}.csv")]


def wait_for(what, check, seconds, step=0.1):
    deadline = time.time() + seconds
    while time.time() < deadline:
        value = check()
        if value:
            return value
        time.sleep(step)
    raise Failed(f"{what}: not within {seconds} s")


def test_replicas():
    net = f"{PREFIX}-net"
    podman("network", "create", net)
    created["networks"].append(net)
    file = "compose.replicas.yaml"
    pg = f"{PREFIX}-postgres"
    pg_s = compose_service(file, "postgres")
    pg_hc = pg_s["healthcheck"]
    start_container(pg, env=compose_env(file, "postgres"), image=PG_IMAGE,
                    volumes=[f"{volume()}:/var/lib/postgresql/data"],
                    extra=["--network", net, "--network-alias", "postgres",
                           "--health-cmd", compose_test(pg_hc)[1], "--health-interval", pg_hc["interval"],
                           "--health-timeout", pg_hc["timeout"], "--health-retries", str(pg_hc["retries"]),
                           "--health-start-period", pg_hc["start_period"]])
    wait_for("postgres healthy", lambda: podman("healthcheck", "run", pg, check=False).returncode == 0, 60, 0.3)
    log(compose_check(file, "postgres", pg))

    replicas = []  # (container, service, server url, replica id)
    for i in (1, 2, 3):
        service = f"mantra-{i}"
        s = compose_service(file, service)
        hc = s["healthcheck"]
        env = compose_env(file, service)
        env.update(MANTRA_JOB_LEASE=str(JOB_LEASE_S), MANTRA_JOB_WORKERS="1", MANTRA_LOG_FORMAT="json")
        name = f"{PREFIX}-{service}"
        grpc = free_port()
        metrics = int(str(s["ports"][0]).split(":")[-1])
        start_container(name, env=env, ports=[(grpc, 50051), (free_port(), metrics)],
                        extra=["--network", net, "--network-alias", service,
                               "--health-cmd", json.dumps(hc["test"][1:]),
                               "--health-interval", hc["interval"], "--health-timeout", hc["timeout"],
                               "--health-retries", str(hc["retries"]), "--health-start-period", hc["start_period"]])
        replicas.append([name, service, f"http://127.0.0.1:{grpc}", None])
    for r in replicas:
        wait_serving(r[2], r[0])
        r[3] = replica_id(r[0])
        need(podman("healthcheck", "run", r[0], check=False).returncode == 0, f"{r[0]} unhealthy")
        # Each replica also publishes its gRPC port on the host's loopback: the client balances
        # over the three itself, where compose puts Envoy (not packaged in Debian) in front.
        log(compose_check(file, r[1], r[0], extra_ports=("50051",)) + " (and gRPC published for the client's own balancing)")
    addresses = [json.loads(podman("inspect", r[0]).stdout)[0]["NetworkSettings"]["Networks"][net]["IPAddress"]
                 for r in replicas]
    need(len(set(addresses)) == 3, f"addresses {addresses}")
    log("three replicas, each its own address on the podman network: " +
        ", ".join(f"{r[1]} {a} ({r[3]})" for r, a in zip(replicas, addresses)))
    servers = [r[2] for r in replicas]
    turn = [0]

    def next_server(alive):
        turn[0] += 1
        return alive[turn[0] % len(alive)]

    # Data through one replica, a model through another (client-side round robin).
    fk = cli(next_server(servers), "sim", "record", "--arm", "wam", "--task", "random", "--duration", "6",
             "--upload", "--name", "fk")["dataset_id"]
    model = cli(next_server(servers), "model", "train", "--dataset", fk, "--inputs", "q", "--outputs", "ee",
                "--hyper", hyper_file(7), "--capacity", "30")["id"]

    # A Learn stream on mantra-3 (to be killed); one on mantra-1 is refused while it is open.
    killed, cut, keeper = replicas[2], replicas[1], replicas[0]
    stream = subprocess.Popen(learn(killed[2], model, 600), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    background.append(stream)
    owner = wait_for("the Learn lease on mantra-3", lambda: [r for r in psql(pg, f"SELECT owner FROM learn_leases WHERE model_id = '{model}'") if r[0].startswith(killed[3])], 30)
    refused = run(learn(keeper[2], model, 0.1), check=False, timeout=60)
    need(refused.returncode != 0 and "another stream" in refused.stderr, f"a second Learn stream was not refused: {refused.stderr}")
    log(f"Learn stream on {killed[1]} holds {model} (lease owner {owner[0][0]}); one on {keeper[1]} is refused: "
        f"{refused.stderr.strip().splitlines()[-1][:120]}")

    def jobs_file(n, seed, hyper_rows=1200):
        path = os.path.join(WORK, f"job{seed}.toml")
        with open(path, "w") as f:
            for k in range(n):
                f.write(f'[[jobs]]\nkind = "train_model"\ndatasets = ["{fk}"]\ninputs = "q"\noutputs = "ee"\n'
                        f'hyper = "auto"\nhyper_rows = {hyper_rows}\nseed = {seed * 100 + k}\n\n')
        return path

    ids = []
    for k in range(9):  # nine Submits, one job each, round robin over the three
        ids += [j["id"] for j in cli(next_server(servers), "job", "submit", jobs_file(1, k))["jobs"]]

    def running_on(r, progress_below=1.0):
        return psql(pg, f"SELECT id FROM jobs WHERE state = 'running' AND lease_owner LIKE '{r[3]}%' "
                        f"AND progress < {progress_below}")

    wait_for(f"a job running on {killed[1]}", lambda: running_on(killed), 60)
    killed_at = time.time()
    podman("kill", killed[0])
    log(f"podman kill {killed[1]} while it runs a job and holds the Learn stream")
    stream.wait(timeout=60)
    need(stream.returncode != 0, "the Learn stream on the killed replica ended well")

    # The Learn lease moves to mantra-1 once the killed one's expires.
    def takes_over():
        p = run(learn(keeper[2], model, 0.1), check=False, timeout=60)
        if p.returncode == 0:
            return True
        need("another stream" in p.stderr, f"Learn on {keeper[1]}: {p.stderr}")
        return False

    wait_for(f"{keeper[1]} takes the model", takes_over, 60, 0.25)
    waited = time.time() - killed_at
    need(waited >= 7, f"{keeper[1]} took the model {waited:.1f} s after the kill, before the lease (10 s) could expire")
    log(f"{keeper[1]} took the model's Learn lease {waited:.1f} s after the kill (lease 10 s, renewed every 2 s)")

    # A Learn stream on mantra-2 too, to be cut off with its job.
    cut_stream = subprocess.Popen(learn(cut[2], model, 600), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    background.append(cut_stream)
    wait_for("the Learn lease on mantra-2", lambda: [r for r in psql(pg, f"SELECT owner FROM learn_leases WHERE model_id = '{model}'") if r[0].startswith(cut[3])], 30)

    # The cut must find a job that outlives the ~2 s its replica takes to notice that the lease
    # cannot be renewed: a 1200-row job took about 3 s alone once the exact fit ran on both
    # cores, and a cut near its end once let it finish first (nothing to stop, so no log line).
    # So these six fit on 2000 rows (about twice as long), and the cut waits for one at most a
    # fifth done, most of its time (the 2000-row refinement, by n³) still ahead.
    alive = [keeper[2], cut[2]]
    for k in range(9, 15):  # six more, over the two left
        ids += [j["id"] for j in cli(next_server(alive), "job", "submit", jobs_file(1, k, 2000))["jobs"]]
    wait_for(f"a job at most a fifth done running on {cut[1]}", lambda: running_on(cut, 0.2), 60)
    cut_at = time.time()
    podman("network", "disconnect", net, cut[0])
    log(f"podman network disconnect {cut[1]} while it runs a job")
    line = wait_for(f"{cut[1]} stops its job", lambda: [l for l in logs(cut[0]).splitlines() if "stopping the job before the lease can expire" in l], 30)[0]
    stamp = json.loads(line)["timestamp"]
    stopped_ms = utc_ms(stamp)
    log(f"{cut[1]} logged, {stopped_ms / 1000 - cut_at:.1f} s after the cut: {json.loads(line)['message']}")
    # Its Learn stream gives the model up before the lease can expire, and another replica
    # gets the model only once it has.
    lease = psql(pg, f"SELECT owner, expires_ms FROM learn_leases WHERE model_id = '{model}'")
    need(lease and lease[0][0].startswith(cut[3]), f"the Learn lease is not mantra-2's: {lease}")
    expires_ms = int(lease[0][1])
    line = wait_for(f"{cut[1]} gives the model up", lambda: [l for l in logs(cut[0]).splitlines() if "giving the model up before the lease can expire" in l], 30)[0]
    gave_up_ms = utc_ms(json.loads(line)["timestamp"])
    need(gave_up_ms < expires_ms, f"gave the model up at {gave_up_ms}, after its lease expired at {expires_ms}")
    wait_for(f"{keeper[1]} takes the model from the cut-off replica", takes_over, 60, 0.25)
    taken_ms = int(time.time() * 1000)
    need(taken_ms >= expires_ms, f"{keeper[1]} took the model at {taken_ms}, before the lease expired at {expires_ms}")
    log(f"{cut[1]} gave its Learn stream's model up {expires_ms - gave_up_ms} ms before the lease expired; "
        f"{keeper[1]} took the model {taken_ms - expires_ms} ms after the expiry")
    time.sleep(max(0.0, stopped_ms / 1000 + JOB_LEASE_S + 1 - time.time()))
    podman("network", "connect", "--alias", cut[1], net, cut[0])
    wait_for(f"{cut[1]} SERVING again through its published port",
             lambda: run([BINARY, "health", "--server", cut[2]], check=False, timeout=10).returncode == 0, 30)
    need(podman("healthcheck", "run", cut[0], check=False).returncode == 0, f"{cut[0]} unhealthy")
    log(f"podman network connect {cut[1]}: SERVING again through its published port, healthy")

    # Every job finishes, exactly once.
    def all_ended():
        rows = psql(pg, "SELECT id, state FROM jobs WHERE kind = 'train_model'")
        return rows if rows and all(r[1] in ("finished", "failed", "cancelled") for r in rows) else None

    jobs = wait_for("every job ends", all_ended, 240, 0.5)
    states = {r[0]: r[1] for r in jobs}
    need(sorted(states) == sorted(ids), f"jobs {sorted(states)} != submitted {sorted(ids)}")
    need(all(s == "finished" for s in states.values()), f"{states}")
    watched = cli(keeper[2], "job", "watch", *ids, timeout=60)
    attempts = psql(pg, "SELECT job_id, attempt, owner, started_ms, ended_ms, coalesce(outcome, '') FROM job_attempts ORDER BY job_id, seq")
    by_job = {}
    for a in attempts:
        by_job.setdefault(a[0], []).append((a[2], int(a[3]), int(a[4]) if a[4] else None, a[5]))
    need(sorted(by_job) == sorted(ids), "an attempt of an unknown job, or a job without one")
    per_replica, interrupted = {}, []
    for job, tries in by_job.items():
        for earlier, later in zip(tries, tries[1:]):
            need(earlier[2] is not None and earlier[2] <= later[1], f"{job}: attempts overlap: {tries}")
        finished = [t for t in tries if t[3] == "finished"]
        need(len(finished) == 1, f"{job}: {len(finished)} finished attempts: {tries}")
        per_replica[finished[0][0].split("/")[0]] = per_replica.get(finished[0][0].split("/")[0], 0) + 1
        for i, t in enumerate(tries):
            if t[3] == "finished":
                continue
            need(t[3] == "lease expired", f"{job}: {tries}")
            nxt = tries[i + 1]
            if t[0].startswith(killed[3]):
                need(nxt[1] >= killed_at * 1000, f"{job}: taken over before the kill: {tries}")
            else:
                need(t[0].startswith(cut[3]), f"{job}: an attempt of {t[0]} was interrupted: {tries}")
                lease_end = t[2] + JOB_LEASE_S * 1000
                need(stopped_ms < lease_end, f"{job}: stopped at {stopped_ms}, its lease ended at {lease_end}")
                need(nxt[1] >= stopped_ms, f"{job}: the next attempt began before the cut-off one stopped")
                log(f"{job}: the cut-off attempt stopped {lease_end - stopped_ms} ms before its lease ended; "
                    f"the next began {nxt[1] - stopped_ms} ms after it stopped, on {nxt[0].split('/')[0]}")
            interrupted.append((job, t[0].split("/")[0]))
    need(any(r.startswith(killed[3]) for _, r in interrupted), "no job of the killed replica was interrupted")
    need(any(r.startswith(cut[3]) for _, r in interrupted), "no job of the cut-off replica was interrupted")
    results = psql(pg, "SELECT result_id FROM jobs WHERE kind = 'train_model'")
    need(len({r[0] for r in results}) == len(ids), "two jobs share a result")
    names = {r[3]: r[1] for r in replicas}
    log(f"{len(ids)} jobs, all finished exactly once (one finished attempt each, none overlapping); "
        f"finished per replica: {', '.join(f'{names[k]} {v}' for k, v in sorted(per_replica.items(), key=lambda kv: names[kv[0]]))}; "
        f"interrupted: {', '.join(f'{names[r]}' for _, r in interrupted)}")
    need(all(j["state"] == "finished" for j in watched["jobs"]), f"{watched}")


def utc_ms(stamp):
    from datetime import datetime, timezone
    whole, _, frac = stamp.rstrip("Z").partition(".")
    t = datetime.strptime(whole, "%Y-%m-%dT%H:%M:%S").replace(tzinfo=timezone.utc).timestamp()
    return int(t * 1000) + int((frac + "000")[:3])


TESTS = [("start", test_start), ("persistence", test_persistence), ("drain", test_drain),
         ("bad-config", test_bad_config), ("limits", test_limits), ("replicas", test_replicas)]


def cleanup():
    for p in background:
        if p.poll() is None:
            p.kill()
            p.wait()
    for c in list(created["containers"]):
        podman("rm", "-f", "-v", "-t", "0", c, check=False)
    for v in created["volumes"]:
        podman("volume", "rm", "-f", v, check=False)
    for n in created["networks"]:
        podman("network", "rm", "-f", n, check=False)


def remove_stale():
    """Containers, volumes and networks of an earlier run that was killed (its pid is gone)."""
    for kind, listing in (("container", ["ps", "-a", "--format", "{{.Names}}"]),
                          ("volume", ["volume", "ls", "--format", "{{.Name}}"]),
                          ("network", ["network", "ls", "--format", "{{.Name}}"])):
        for name in podman(*listing, check=False).stdout.split():
            m = re.match(r"mantra-test-(\d+)-", name)
            if m and not os.path.exists(f"/proc/{m.group(1)}"):
                rm = ["rm", "-f", "-v", "-t", "0"] if kind == "container" else [kind, "rm", "-f"]
                podman(*rm, name, check=False)


def main():
    global BINARY, WORK
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "mantra"))
    ap.add_argument("--only", nargs="*")
    args = ap.parse_args()
    BINARY = os.path.abspath(args.binary)
    WORK = tempfile.mkdtemp(prefix="mantra-image-test-")
    passed, failed, total = 0, 0, time.time()
    remove_stale()
    try:
        for name, test in TESTS:
            if args.only and name not in args.only:
                continue
            print(f"test-image: {name}", flush=True)
            started = time.time()
            try:
                test()
                passed += 1
                print(f"test-image: {name}: ok ({time.time() - started:.1f} s)", flush=True)
            except Exception as e:  # noqa: BLE001  (a bug in a test fails that test, not the run)
                failed += 1
                detail = "" if isinstance(e, Failed) else "\n" + traceback.format_exc()
                print(f"test-image: {name}: FAILED ({time.time() - started:.1f} s): {e}{detail}", flush=True)
    finally:
        cleanup()
        shutil.rmtree(WORK, ignore_errors=True)
    print(f"test-image: all tests {time.time() - total:.1f} s")
    print(f"{passed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
