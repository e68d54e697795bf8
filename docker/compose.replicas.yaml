# Three mantra replicas sharing one PostgreSQL database, behind Envoy on one gRPC port:
#   docker compose -f docker/compose.replicas.yaml up --build
# Clients use http://localhost:50051 as with one node. docker/check_replicas_config.py checks
# that this file and docker/envoy.replicas.yaml agree.
#
# What ran (docker/test-image.sh, in .ci/run; no Docker engine, so podman, not compose):
# postgres and mantra-1..3 as containers on one podman network, with this file's environment,
# volume, health checks and container ports, compared with this file while they run
# (docker/test_image.py). The differences: PostgreSQL is an image of Debian's postgresql-15
# package (docker/postgres.Containerfile, the same POSTGRES_* and data path), not postgres:15;
# the balancer is not run, since Envoy is not packaged in Debian and no registry is reachable:
# it stays as written here, untested, and the test's client balances over the replicas itself
# (each replica publishes its gRPC port too); shorter job leases (MANTRA_JOB_LEASE=4), one job
# worker and JSON logs; no restart policy (a killed replica must stay dead).
#
# Credentials come from the environment (or docker compose --env-file FILE); the defaults
# are for trying it out only. The password is put into MANTRA_DB's URL as it is, so keep it to
# URL-safe characters (letters, digits, - . _ ~). Keep the block style with no YAML anchors:
# the check script reads this file without PyYAML.
name: mantra-replicas
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-mantra}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mantra}
      POSTGRES_DB: ${POSTGRES_DB:-mantra}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    # Over TCP, so the temporary socket-only server of the first start does not count.
    # $$ leaves the variables to the container's shell.
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    # Not published: only the replicas reach it. To reach it from the host, add
    # ports: ["127.0.0.1:5432:5432"].
    restart: unless-stopped

  # The replicas are the same image with the same settings except the metrics port. Each
  # publishes only its metrics, on the host's loopback (no auth); gRPC goes through Envoy.
  mantra-1:
    image: mantra:replicas
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      MANTRA_ADDR: "0.0.0.0:50051"
      MANTRA_DB: "postgres://${POSTGRES_USER:-mantra}:${POSTGRES_PASSWORD:-mantra}@postgres:5432/${POSTGRES_DB:-mantra}"
      MANTRA_METRICS_ADDR: "0.0.0.0:9464"
      # Seconds until a job of a replica that died goes back to the queue (default 15).
      # MANTRA_JOB_LEASE: "15"
      # MANTRA_AUTH_TOKENS: /etc/mantra/tokens.toml   (mount the same token file in each)
    ports:
      - "127.0.0.1:9464:9464"   # Prometheus metrics of mantra-1
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "mantra", "health", "--server", "http://127.0.0.1:50051"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    # SIGTERM turns health NOT_SERVING, drains for MANTRA_SHUTDOWN_GRACE (15 s) and puts
    # running jobs back on the queue; give it longer than the grace.
    stop_grace_period: 30s
    restart: unless-stopped

  mantra-2:
    image: mantra:replicas
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      MANTRA_ADDR: "0.0.0.0:50051"
      MANTRA_DB: "postgres://${POSTGRES_USER:-mantra}:${POSTGRES_PASSWORD:-mantra}@postgres:5432/${POSTGRES_DB:-mantra}"
      MANTRA_METRICS_ADDR: "0.0.0.0:9465"
      # MANTRA_JOB_LEASE: "15"
    ports:
      - "127.0.0.1:9465:9465"   # Prometheus metrics of mantra-2
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "mantra", "health", "--server", "http://127.0.0.1:50051"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    stop_grace_period: 30s
    restart: unless-stopped

  mantra-3:
    image: mantra:replicas
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      MANTRA_ADDR: "0.0.0.0:50051"
      MANTRA_DB: "postgres://${POSTGRES_USER:-mantra}:${POSTGRES_PASSWORD:-mantra}@postgres:5432/${POSTGRES_DB:-mantra}"
      MANTRA_METRICS_ADDR: "0.0.0.0:9466"
      # MANTRA_JOB_LEASE: "15"
    ports:
      - "127.0.0.1:9466:9466"   # Prometheus metrics of mantra-3
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "mantra", "health", "--server", "http://127.0.0.1:50051"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    stop_grace_period: 30s
    restart: unless-stopped

  # The one published gRPC port. Envoy balances each call (not each connection) round robin
  # over the replicas its own grpc.health.v1 checks find SERVING, and never times out a
  # stream by its length (see envoy.replicas.yaml). It waits only for the replicas to start,
  # not to be healthy, so one broken replica does not keep the port closed.
  balancer:
    image: envoyproxy/envoy:v1.34-latest
    command: ["-c", "/etc/envoy/envoy.yaml"]
    volumes:
      - ./envoy.replicas.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "50051:50051"   # gRPC, plaintext HTTP/2
    depends_on:
      mantra-1:
        condition: service_started
      mantra-2:
        condition: service_started
      mantra-3:
        condition: service_started
    restart: unless-stopped

volumes:
  postgres-data:
