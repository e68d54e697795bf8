# One mantra node with a named volume: docker compose -f docker/compose.yaml up --build
# No Docker engine runs on the development machines, so compose itself is not run there. What
# runs in .ci/run (docker/test-image.sh) is this service as podman containers of the same
# image: this environment, a named volume at /data, container ports 50051 and 9464 published
# (on the host's loopback, free host ports), the image's HEALTHCHECK and a 30 s stop grace;
# docker/test_image.py compares each running container with this file (podman inspect).
services:
  mantra:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"   # gRPC
      - "9464:9464"     # Prometheus metrics (MANTRA_METRICS_ADDR): no auth, keep it internal
    volumes:
      - mantra-data:/data
      # Tokens by SHA-256 digest (mantra token new --tenant T); mounted read-only.
      # - ./tokens.toml:/etc/mantra/tokens.toml:ro
      # TLS certificate and key.
      # - ./tls:/etc/mantra/tls:ro
    environment:
      MANTRA_METRICS_ADDR: "0.0.0.0:9464"
      # MANTRA_AUTH_TOKENS: /etc/mantra/tokens.toml
      # MANTRA_TLS_CERT: /etc/mantra/tls/cert.pem
      # MANTRA_TLS_KEY: /etc/mantra/tls/key.pem
      # With TLS, the health check must speak it too:
      # MANTRA_SERVER: https://localhost:50051
      # MANTRA_CA: /etc/mantra/tls/cert.pem
      # MANTRA_MAX_DATASET_BYTES: "2147483648"
      # MANTRA_JOB_WORKERS: "4"
    # SIGTERM turns health NOT_SERVING, drains requests for MANTRA_SHUTDOWN_GRACE (15 s),
    # puts running jobs back on the queue and exits 0; give it longer than the grace.
    stop_grace_period: 30s
    restart: unless-stopped
volumes:
  mantra-data:
