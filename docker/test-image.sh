#!/usr/bin/env bash
# The image built and run for real with podman: docker/build-image.sh, then the lifecycle and
# replica tests of docker/test_image.py against the running containers. The end of .ci/run.
#
#   bash docker/test-image.sh [path/to/mantra]     (default target/release/mantra)
#
# As root it installs podman, runc and debootstrap from Debian's packages when they are
# missing. Where they cannot be had, or podman cannot run a container here, it prints one
# line saying why and exits 0, so a machine without podman passes.
set -euo pipefail
cd "$(dirname "$0")/.."
binary="${1:-target/release/mantra}"
skip() { echo "test-image: skipped: $*"; exit 0; }
started=$SECONDS

[ "$(id -u)" = 0 ] || skip "needs root (debootstrap, podman networks and published ports); run as root"
missing=()
for tool in podman runc debootstrap objcopy; do
    command -v "$tool" >/dev/null || missing+=("$tool")
done
if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null || skip "${missing[*]} missing and no apt-get to install them"
    echo "test-image: installing podman runc debootstrap binutils (missing: ${missing[*]})"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        podman runc debootstrap binutils; } >/tmp/mantra-test-image-apt.log 2>&1 \
        || skip "apt-get install podman runc debootstrap failed: $(tail -1 /tmp/mantra-test-image-apt.log)"
    echo "test-image: installed in $((SECONDS - started)) s"
fi
. docker/podman-env.sh
podman info >/dev/null 2>&1 || skip "podman does not work here: $(podman info 2>&1 | tail -1)"

# Can podman run a container at all? On the debootstrapped base, which the build needs anyway.
bash docker/build-image.sh --base-only
probe="$(podman run --rm --network none localhost/debian:bookworm-slim true 2>&1)" \
    || skip "podman cannot run a container here: $(printf '%s\n' "$probe" | grep -v 'level=' | tail -1)"
bash docker/build-image.sh "$binary"
echo "test-image: images ready after $((SECONDS - started)) s"
python3 docker/test_image.py --binary "$binary"
echo "test-image: build and tests took $((SECONDS - started)) s"
