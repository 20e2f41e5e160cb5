# A local stand-in for postgis/postgis, for hosts that cannot pull it (deploy/base-images.sh
# builds it as openflame-local/postgis:15-3.3 and sets POSTGIS_IMAGE). Debian's PostgreSQL 15 and
# PostGIS 3.3 behind an entrypoint with the public image's interface: POSTGRES_USER,
# POSTGRES_PASSWORD and POSTGRES_DB initialise an empty $PGDATA (the user a superuser, the
# postgis extension created in POSTGRES_DB), clients authenticate with scram-sha-256, and the
# first-start initialisation listens on the socket only. Data are not compatible with
# postgis/postgis:16 (another PostgreSQL major version): pick one image per volume.
# Build context: deploy/postgis.
ARG DEBIAN_IMAGE=debian:bookworm-slim
FROM ${DEBIAN_IMAGE}

# The public image's uid/gid (999), so that a volume's ownership means the same in both.
RUN groupadd --system --gid 999 postgres \
 && useradd --system --uid 999 --gid postgres --home-dir /var/lib/postgresql --shell /bin/bash postgres \
 && apt-get update \
 && apt-get install -y --no-install-recommends postgresql-15 postgresql-15-postgis-3 postgresql-15-postgis-3-scripts \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
 && install -d -o postgres -g postgres -m 0700 /var/lib/postgresql/data \
 && install -d -o postgres -g postgres -m 2775 /var/run/postgresql

COPY entrypoint.sh /usr/local/bin/openflame-postgis-entrypoint
ENV PATH=/usr/lib/postgresql/15/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PGDATA=/var/lib/postgresql/data \
    LANG=C.UTF-8
USER postgres
WORKDIR /var/lib/postgresql
EXPOSE 5432
# Fast shutdown on `docker stop` (as the public image).
STOPSIGNAL SIGINT
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=5 \
    CMD ["sh", "-c", "pg_isready -h 127.0.0.1 -U \"${POSTGRES_USER:-postgres}\" -d \"${POSTGRES_DB:-${POSTGRES_USER:-postgres}}\""]
ENTRYPOINT ["sh", "/usr/local/bin/openflame-postgis-entrypoint"]
CMD ["postgres"]
