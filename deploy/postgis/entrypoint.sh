#!/bin/sh
# Entrypoint of the local PostGIS stand-in (deploy/postgis/Dockerfile), the public
# postgis/postgis image's interface:
#   entrypoint.sh postgres [ARGS...]
#       on an empty $PGDATA: initdb with POSTGRES_USER (a superuser; default postgres) and
#       POSTGRES_PASSWORD (required), scram-sha-256 for every TCP client, listen on all
#       addresses; create POSTGRES_DB (default: the user's name) and the postgis extension in
#       it, on a server that listens on its socket only; then exec postgres (PID 1).
#   entrypoint.sh ANY OTHER COMMAND     runs it as is.
# An initialisation that was cut off (the container killed midway) is not mistaken for a
# finished one: the marker file is written last, and a data directory without it is refused.
set -eu

if [ "${1:-}" != "postgres" ]; then
    exec "$@"
fi

PGDATA=${PGDATA:-/var/lib/postgresql/data}
user=${POSTGRES_USER:-postgres}
db=${POSTGRES_DB:-$user}
marker="$PGDATA/.openflame-initialised"

if [ ! -s "$PGDATA/PG_VERSION" ]; then
    if [ -z "${POSTGRES_PASSWORD:-}" ]; then
        echo "entrypoint: POSTGRES_PASSWORD is not set (the database is not initialised)" >&2
        exit 1
    fi
    if [ -n "$(ls -A "$PGDATA" 2>/dev/null)" ]; then
        echo "entrypoint: $PGDATA is not empty but holds no database; empty it" >&2
        exit 1
    fi
    pwfile=$(mktemp)
    printf '%s\n' "$POSTGRES_PASSWORD" >"$pwfile"
    initdb -D "$PGDATA" --username="$user" --pwfile="$pwfile" -E UTF8 --locale=C.UTF-8 \
        --auth-local=trust --auth-host=scram-sha-256 >/dev/null
    rm -f "$pwfile"
    echo "host all all all scram-sha-256" >>"$PGDATA/pg_hba.conf"
    echo "listen_addresses = '*'" >>"$PGDATA/postgresql.conf"
    # Socket only while initialising: a TCP health check passes only once the real server runs.
    pg_ctl -D "$PGDATA" -o "-c listen_addresses=''" -w start >/dev/null
    if [ "$db" != "postgres" ]; then
        # psql interpolates :"db" (quoted as an identifier) in its input, not in -c.
        echo 'CREATE DATABASE :"db";' | psql -v ON_ERROR_STOP=1 -q -U "$user" -d postgres -v db="$db"
    fi
    psql -v ON_ERROR_STOP=1 -q -U "$user" -d "$db" -c 'CREATE EXTENSION IF NOT EXISTS postgis'
    pg_ctl -D "$PGDATA" -m fast -w stop >/dev/null
    : >"$marker"
    echo "entrypoint: initialised $PGDATA (user $user, database $db, postgis)" >&2
elif [ ! -e "$marker" ]; then
    echo "entrypoint: $PGDATA holds a database whose initialisation did not finish; empty the volume" >&2
    exit 1
fi

exec "$@"
