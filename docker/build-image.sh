#!/usr/bin/env bash
# Builds the mantra image with podman where no image registry is reachable, from the same
# docker/Dockerfile that `docker build` uses, and the PostgreSQL image the replica test runs.
#
#   bash docker/build-image.sh [path/to/mantra]      (default target/release/mantra; as root)
#   bash docker/build-image.sh --base-only           (step 1 only)
#
# 1. localhost/debian:bookworm-slim, the Dockerfile's base: `debootstrap --variant=minbase
#    bookworm` from Debian's packages, trimmed (apt lists, docs, man pages), imported with
#    `podman import`. Skipped when podman's store already has it; otherwise the rootfs
#    tarball cached in target/container-cache/ (ignored) is imported, and only a run with
#    neither debootstraps.
# 2. localhost/mantra:latest: `podman build --target packed`, the
#    Dockerfile stage that packs a binary built outside the image by cargo. The rust:bookworm
#    builder stage cannot be pulled here; it stays the Dockerfile's default for docker users.
#    The binary is a copy stripped of its debug info (`objcopy --strip-debug`; the symbols
#    stay, so a backtrace still names functions).
# 3. localhost/mantra-postgres:15: docker/postgres.Containerfile, PostgreSQL 15 from Debian's
#    postgresql-15 package on the same base (the replica test's database).
# Prints each step's time and the images' sizes.
set -euo pipefail
cd "$(dirname "$0")/.."
. docker/podman-env.sh
cache="$MANTRA_CONTAINER_CACHE"
binary="${1:-target/release/mantra}"
base_only=false
if [ "$binary" = --base-only ]; then base_only=true; fi
mirror="${MANTRA_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
base=localhost/debian:bookworm-slim
step_start=$SECONDS
step() { echo "build-image: $1 ($((SECONDS - step_start)) s)"; step_start=$SECONDS; }

rootfs_tar="$cache/debian-bookworm-minbase.tar"
# Podman's own store may already hold the base (a fresh clone on the same machine): then the
# rootfs is not needed at all.
if ! podman image exists "$base" && [ ! -s "$rootfs_tar" ]; then
    command -v debootstrap >/dev/null || { echo "build-image: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }
    dir="$cache/rootfs.tmp"
    rm -rf "$dir"
    echo "build-image: debootstrap --variant=minbase bookworm from $mirror"
    debootstrap --variant=minbase bookworm "$dir" "$mirror" >"$cache/debootstrap.log" 2>&1 \
        || { tail -20 "$cache/debootstrap.log" >&2; exit 1; }
    # What debian:bookworm-slim leaves out too: package lists, downloaded .debs, docs.
    rm -rf "$dir"/var/lib/apt/lists/* "$dir"/var/cache/apt/archives/*.deb \
        "$dir"/usr/share/doc/* "$dir"/usr/share/man/* "$dir"/usr/share/info/* \
        "$dir"/var/log/*.log "$dir"/var/log/apt/* "$dir"/var/cache/debconf/*-old
    # Like the official slim image: no docs or man pages from later installs either.
    cat >"$dir/etc/dpkg/dpkg.cfg.d/docker-slim" <<'CFG'
path-exclude /usr/share/doc/*
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
CFG
    tar -C "$dir" --numeric-owner -cf "$rootfs_tar.tmp" .
    mv "$rootfs_tar.tmp" "$rootfs_tar"
    rm -rf "$dir"
    step "debootstrapped $(du -sh "$rootfs_tar" | cut -f1) rootfs, cached in $rootfs_tar"
fi
if ! podman image exists "$base"; then
    podman import --change 'CMD ["bash"]' "$rootfs_tar" "$base" >/dev/null
    step "imported $base"
fi
$base_only && exit 0

# The packed stage's binary: a stripped copy, where the .dockerignore lets it into the context.
[ -x "$binary" ] || { echo "build-image: no binary at $binary (cargo build --release --bin mantra)" >&2; exit 1; }
objcopy --strip-debug "$binary" "$cache/mantra.tmp"
mv "$cache/mantra.tmp" "$cache/mantra"
step "stripped $binary ($(du -h "$binary" | cut -f1)) to $cache/mantra ($(du -h "$cache/mantra" | cut -f1))"
# --pull=never: debian:bookworm-slim resolves to the local base, never a registry.
podman build --pull=never --quiet --format docker -f docker/Dockerfile --target packed \
    --build-arg MANTRA_BINARY=target/container-cache/mantra -t localhost/mantra:latest . >/dev/null
step "built localhost/mantra:latest (docker/Dockerfile --target packed)"

# Its apt-get layer is cached by podman: only the first build (or a changed file) installs.
podman build --pull=never --quiet --format docker --network host -f docker/postgres.Containerfile \
    -t localhost/mantra-postgres:15 docker >/dev/null
step "built localhost/mantra-postgres:15 (docker/postgres.Containerfile)"
podman images --filter reference=localhost/mantra --filter reference=localhost/mantra-postgres \
    --filter reference=localhost/debian --format 'build-image: {{.Repository}}:{{.Tag}} {{.Size}}'
