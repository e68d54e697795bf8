#!/usr/bin/env bash
# Python interop checks: builds a venv with stock grpcio, generates stubs from proto/ only,
# starts the release server on a free port with a temporary database, and runs interop.py
# (data sets, errors, health, reflection), align_reference.py (alignments against numpy) and
# model_reference.py (GP models against scikit-learn, and a Learn stream in a loop) and
# jobs_reference.py (batch jobs against the synchronous RPCs and numpy),
# inference_reference.py (the Open Inference Protocol from tritonclient, against Predict and
# Transform), and access_reference.py (tokens, tenants and TLS, on a second server it starts
# itself).
set -euo pipefail
cd "$(dirname "$0")/../.."

work=$(mktemp -d)
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
  rm -rf "$work"
}
trap cleanup EXIT

venv=${MANTRA_INTEROP_VENV:-target/interop-venv}
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
  grpcio grpcio-tools grpcio-health-checking grpcio-reflection numpy scikit-learn cryptography \
  'tritonclient[grpc,http]' mcap mcap-ros2-support

mkdir -p "$work/stubs"
"$venv/bin/python" -m grpc_tools.protoc -I proto \
  --python_out="$work/stubs" --grpc_python_out="$work/stubs" proto/mantra/v1/*.proto

bin=target/release/mantra
[ -x "$bin" ] || cargo build --release --bin mantra
"$bin" serve --addr 127.0.0.1:0 --http-addr 127.0.0.1:0 --db "sqlite://$work/interop.db" \
  >"$work/server.out" 2>"$work/server.log" &
server_pid=$!
addr=""
for _ in $(seq 1 100); do
  addr=$(sed -n 's/^mantra listening on //p' "$work/server.out" | head -n 1)
  [ -n "$addr" ] && break
  sleep 0.1
done
if [ -z "$addr" ]; then
  echo "interop: the server did not start" >&2
  cat "$work/server.log" >&2
  exit 1
fi

PYTHONPATH="$work/stubs" "$venv/bin/python" tests/interop/interop.py --server "$addr"
PYTHONPATH="$work/stubs" "$venv/bin/python" tests/interop/align_reference.py --server "$addr"
PYTHONPATH="$work/stubs" "$venv/bin/python" tests/interop/model_reference.py --server "$addr"
PYTHONPATH="$work/stubs" "$venv/bin/python" tests/interop/jobs_reference.py --server "$addr"
rest=$(sed -n 's|^mantra inference REST on http://\(.*\)/v2$|\1|p' "$work/server.out" | head -n 1)
PYTHONPATH="$work/stubs:tests/interop" "$venv/bin/python" tests/interop/inference_reference.py --server "$addr" --rest "$rest"
PYTHONPATH="$work/stubs:tests/interop" "$venv/bin/python" tests/interop/access_reference.py --bin "$bin"
PYTHONPATH="$work/stubs:tests/interop" "$venv/bin/python" tests/interop/mcap_reference.py --server "$addr"
