# docker compose -f docker/compose.yaml up --build
services:
  mantra:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"
    volumes:
      - mantra-data:/data
    environment:
      RUST_LOG: info
      # MANTRA_MAX_DATASET_BYTES: "2147483648"
    stop_grace_period: 30s
    restart: unless-stopped
volumes:
  mantra-data:
