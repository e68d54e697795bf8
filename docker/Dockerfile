# mantra server image. Build from the repository root, in one of two ways:
#
#   docker build -f docker/Dockerfile -t mantra .
#       The default (last) stage: the binary is compiled in the rust:1.95-bookworm stage.
#       No protoc is needed (build.rs compiles proto/ with protox); SQLite is bundled.
#
#   docker build -f docker/Dockerfile --target packed --build-arg MANTRA_BINARY=PATH -t mantra .
#       Packs a binary built outside the image by `cargo build --release --bin mantra` on a
#       glibc 2.36 host (Debian 12) or older; PATH is relative to the repository root
#       (default target/container-cache/mantra, the stripped copy docker/build-image.sh
#       makes). What docker/build-image.sh does with podman where no registry is reachable.
#
# Both stages are the same image but for where the binary comes from: user, volume,
# environment, health check and command are set once, in the runtime stage. Each build skips
# the stages its target does not need (BuildKit, Docker's default builder since 23.0, and
# podman do; the legacy builder, DOCKER_BUILDKIT=0, would build `packed` too and need the file).
FROM debian:bookworm-slim AS runtime
RUN useradd --system --uid 10001 --home-dir /data mantra \
    && mkdir -p /data && chown mantra /data
USER mantra
VOLUME ["/data"]
ENV MANTRA_ADDR=0.0.0.0:50051 \
    MANTRA_DB=sqlite:///data/mantra.db \
    MANTRA_SERVER=http://127.0.0.1:50051
EXPOSE 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s CMD ["mantra", "health"]
# SIGTERM (docker stop) turns health NOT_SERVING, drains requests, then exits.
STOPSIGNAL SIGTERM
ENTRYPOINT ["mantra"]
CMD ["serve"]

FROM runtime AS packed
ARG MANTRA_BINARY=target/container-cache/mantra
COPY ${MANTRA_BINARY} /usr/local/bin/mantra

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin mantra

FROM runtime
COPY --from=build /src/target/release/mantra /usr/local/bin/mantra
