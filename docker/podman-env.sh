# Sourced by docker/build-image.sh and docker/test-image.sh: podman settings this machine
# needs. crun (podman's default runtime) fails on a cgroup v1 / hybrid host, so runc; the
# default rlimits cannot be set inside this sandbox ("setrlimit RLIMIT_NOFILE: Operation
# not permitted"), so fixed ones. A containers.conf of our own, under the ignored cache
# directory, says both; CONTAINERS_CONF points podman at it. Nothing outside the repository
# is changed.
# Always this checkout's own (the packed binary must be inside the build context).
MANTRA_CONTAINER_CACHE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/target/container-cache"
mkdir -p "$MANTRA_CONTAINER_CACHE"
# (A CONTAINERS_CONF of the caller's own wins; ours is written afresh each time.)
if [ -z "${CONTAINERS_CONF:-}" ] || [ "$CONTAINERS_CONF" = "$MANTRA_CONTAINER_CACHE/containers.conf" ]; then
    cat >"$MANTRA_CONTAINER_CACHE/containers.conf" <<'CONF'
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
CONF
    export CONTAINERS_CONF="$MANTRA_CONTAINER_CACHE/containers.conf"
fi
export MANTRA_CONTAINER_CACHE
