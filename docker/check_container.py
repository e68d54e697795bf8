#!/usr/bin/env python3
"""Runs the release binary the way docker/Dockerfile runs it, without a Docker engine.

What is the same as the image: the ENTRYPOINT and CMD (the command line), every ENV value,
the HEALTHCHECK command, a non-root user (nobody here, uid 10001 in the image), a working
directory the user cannot write (the image's is /data; here an empty read-only one), and
one writable directory standing in for the /data volume.

What differs, and why: the binary is target/release/mantra copied beside the check, not
one built in the image's rust:bookworm stage; the /data prefix of MANTRA_DB is rewritten to
the stand-in directory; and the port in MANTRA_ADDR and MANTRA_SERVER is a free one (CI may
have 50051 taken). Nothing else is changed.

It checks that the server starts, the HEALTHCHECK passes, a client can upload and list a
data set, SIGTERM stops it with exit code 0 within the grace period, its log holds no ANSI
colour codes, and it wrote nothing outside the data directory.

docker/test-image.sh runs the real image with podman; this check stays for machines without it.

Usage: docker/check_container.py [path/to/mantra]   (run as root: it drops to nobody)
"""

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def dockerfile():
    """ENV, ENTRYPOINT, CMD and the HEALTHCHECK command of the runtime stage (`AS runtime`,
    which both the default stage and `packed` build on)."""
    text = open(os.path.join(ROOT, "docker", "Dockerfile")).read()
    text = re.sub(r"\\\n", " ", text)  # join continued lines
    stages = [s for s in text.split("\nFROM ")[1:] if s.split("\n", 1)[0].endswith(" AS runtime")]
    assert len(stages) == 1, "the Dockerfile has no single stage named runtime"
    stage = stages[0]
    env, entrypoint, cmd, health = {}, None, None, None
    for line in stage.splitlines():
        line = line.strip()
        if line.startswith("ENV "):
            for item in shlex.split(line[4:]):
                key, _, value = item.partition("=")
                env[key] = value
        elif line.startswith("ENTRYPOINT "):
            entrypoint = json.loads(line[len("ENTRYPOINT ") :])
        elif line.startswith("CMD "):
            cmd = json.loads(line[4:])
        elif line.startswith("HEALTHCHECK "):
            health = json.loads(line.split(" CMD ", 1)[1])
    assert entrypoint and cmd and health, "the Dockerfile lacks ENTRYPOINT, CMD or HEALTHCHECK"
    return env, entrypoint, cmd, health


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main():
    binary = sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "target", "release", "mantra")
    env_file, entrypoint, cmd, health = dockerfile()
    assert entrypoint[0] == "mantra", entrypoint
    base = tempfile.mkdtemp(prefix="mantra-container-")
    bindir = os.path.join(base, "bin")
    data = os.path.join(base, "data")
    workdir = os.path.join(base, "empty")
    for d in (bindir, data, workdir):
        os.mkdir(d)
    shutil.copy(binary, os.path.join(bindir, "mantra"))
    os.chmod(base, 0o755)
    os.chmod(bindir, 0o755)
    os.chmod(workdir, 0o555)  # nobody cannot write here
    drop = []
    if os.geteuid() == 0:
        os.chown(data, 65534, 65534)
        drop = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--"]

    port = free_port()
    env = {"PATH": bindir + ":/usr/bin:/bin"}
    for key, value in env_file.items():
        value = value.replace("/data/", data + "/")
        value = re.sub(r":50051$", f":{port}", value)
        env[key] = value
    print("environment:", json.dumps(env, sort_keys=True))
    argv = drop + entrypoint + cmd
    print("command:", " ".join(argv))
    log_path = os.path.join(base, "server.log")
    log = open(log_path, "wb")
    server = subprocess.Popen(argv, cwd=workdir, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        ok = False
        for _ in range(200):
            probe = subprocess.run(drop + health, cwd=workdir, env=env, capture_output=True)
            if probe.returncode == 0:
                ok = True
                break
            if server.poll() is not None:
                break
            time.sleep(0.05)
        assert ok, f"HEALTHCHECK {health} never passed; log:\n{open(log_path).read()}"
        print("healthcheck:", probe.stdout.decode().strip())

        csv = os.path.join(data, "check.csv")
        with open(csv, "w") as f:
            f.write("t,q1,x\n0,0.5,1\n0.01,0.25,2\n")
        os.chmod(csv, 0o644)
        up = subprocess.run(
            drop + ["mantra", "dataset", "--json", "upload", csv, "--name", "check"],
            cwd=workdir, env=env, capture_output=True,
        )
        assert up.returncode == 0, up
        listed = subprocess.run(
            drop + ["mantra", "dataset", "--json", "list"], cwd=workdir, env=env, capture_output=True
        )
        assert listed.returncode == 0 and b'"check"' in listed.stdout, listed
        print("upload and list: ok")

        started = time.time()
        server.send_signal(signal.SIGTERM)
        code = server.wait(timeout=60)
        assert code == 0, f"exit code {code} after SIGTERM; log:\n{open(log_path).read()}"
        print(f"SIGTERM: exit 0 after {time.time() - started:.2f} s")
    finally:
        if server.poll() is None:
            server.kill()
        log.close()

    text = open(log_path, "rb").read()
    assert b"\x1b[" not in text, "the log holds ANSI colour codes"
    assert os.listdir(workdir) == [], f"wrote into the working directory: {os.listdir(workdir)}"
    stored = sorted(os.listdir(data))
    assert any(name.startswith("mantra.db") for name in stored), stored
    print("data directory:", stored)
    print("log lines:", len(text.splitlines()))
    shutil.rmtree(base, ignore_errors=True)
    print("container command check: ok")


if __name__ == "__main__":
    main()
