# PostgreSQL 15 from Debian's postgresql-15 package, for the replica test where the official
# postgres image cannot be pulled (docker/build-image.sh builds it with podman on the local
# debootstrapped base). It keeps the official image's interface that compose.replicas.yaml
# uses: POSTGRES_USER, POSTGRES_PASSWORD and POSTGRES_DB on the first start, the data in
# /var/lib/postgresql/data, TCP on 5432 with password (scram-sha-256) logins, and
# pg_isready on PATH for the health check.
FROM localhost/debian:bookworm-slim
RUN mkdir -p /etc/postgresql-common \
    && echo 'create_main_cluster = false' >/etc/postgresql-common/createcluster.conf \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql-15 \
    && rm -rf /var/lib/apt/lists/* \
    && mkdir -p /var/lib/postgresql/data && chown postgres:postgres /var/lib/postgresql/data \
    && chmod 700 /var/lib/postgresql/data
COPY postgres-entrypoint.sh /usr/local/bin/postgres-entrypoint.sh
ENV PATH=/usr/lib/postgresql/15/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
USER postgres
VOLUME ["/var/lib/postgresql/data"]
EXPOSE 5432
# Fast shutdown: open sessions are ended, not waited for.
STOPSIGNAL SIGINT
ENTRYPOINT ["/usr/local/bin/postgres-entrypoint.sh"]
