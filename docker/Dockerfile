# mantra server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t mantra .
# No protoc is needed: build.rs compiles proto/ with protox. SQLite is bundled.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin mantra

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data mantra \
    && mkdir -p /data && chown mantra /data
COPY --from=build /src/target/release/mantra /usr/local/bin/mantra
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
