#!/usr/bin/env bash
# A throwaway PostgreSQL cluster on 127.0.0.1 for the trial store's tests.
#
#   eval "$(.ci/postgres.sh)"        # install if missing, start, create the DB, export the URL
#   .ci/postgres.sh stop             # stop it (its data directory stays for the next start)
#   .ci/postgres.sh destroy          # stop it and delete its data directory
#
# Idempotent: a running cluster is reused, an existing data directory is not
# re-initialised, an existing database is kept. Only the `export ...` line goes
# to stdout; everything else goes to stderr. Settings (environment):
#   CALIB_PG_PORT (54329), CALIB_PG_DIR (${TMPDIR:-/tmp}/calib-pg-$PORT),
#   CALIB_PG_DB (calib_test), CALIB_PG_PASSWORD (calib-test).
# PostgreSQL refuses to run as root, so as root the server runs as the
# `postgres` user (Debian's package creates it).
set -euo pipefail

PORT="${CALIB_PG_PORT:-54329}"
DIR="${CALIB_PG_DIR:-${TMPDIR:-/tmp}/calib-pg-$PORT}"
DB="${CALIB_PG_DB:-calib_test}"
PASSWORD="${CALIB_PG_PASSWORD:-calib-test}"
SUPERUSER=postgres

log() { echo "postgres.sh: $*" >&2; }

find_bin() {
    ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1
}

BIN="$(find_bin)"
if [ -z "$BIN" ] || [ ! -x "$BIN/initdb" ]; then
    if [ "${1:-start}" != start ]; then log "PostgreSQL is not installed"; exit 0; fi
    log "installing PostgreSQL (apt-get install postgresql)"
    SUDO=""
    [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq postgresql >&2
    BIN="$(find_bin)"
fi

if [ "$(id -u)" = 0 ]; then
    RUNAS=(runuser -u postgres --)
    OWNER=postgres
else
    RUNAS=()
    OWNER="$(id -un)"
fi
pg() { "${RUNAS[@]}" "$@"; }

running() { "$BIN/pg_isready" -q -h 127.0.0.1 -p "$PORT"; }

case "${1:-start}" in
stop | destroy)
    if [ -f "$DIR/data/postmaster.pid" ]; then
        pg "$BIN/pg_ctl" -D "$DIR/data" -m fast -w stop >&2 || true
    fi
    if [ "$1" = destroy ]; then rm -rf "$DIR"; log "removed $DIR"; fi
    exit 0
    ;;
start) ;;
*)
    log "usage: $0 [start|stop|destroy]"
    exit 2
    ;;
esac

mkdir -p "$DIR"
chown "$OWNER" "$DIR"
chmod 700 "$DIR"

if [ ! -f "$DIR/data/PG_VERSION" ]; then
    log "initialising a cluster in $DIR/data"
    printf '%s\n' "$PASSWORD" >"$DIR/pwfile"
    chown "$OWNER" "$DIR/pwfile"
    pg "$BIN/initdb" -D "$DIR/data" -U "$SUPERUSER" --auth=scram-sha-256 --pwfile="$DIR/pwfile" \
        --encoding=UTF8 --locale=C.UTF-8 >&2
    rm -f "$DIR/pwfile"
fi

if ! running; then
    log "starting the server on 127.0.0.1:$PORT"
    pg "$BIN/pg_ctl" -D "$DIR/data" -l "$DIR/server.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -p $PORT -c unix_socket_directories='$DIR' -c fsync=off -c max_connections=50" \
        start >&2
fi

export PGPASSWORD="$PASSWORD"
psql_do() { "$BIN/psql" -h 127.0.0.1 -p "$PORT" -U "$SUPERUSER" -d postgres -v ON_ERROR_STOP=1 -qtAc "$1"; }
if [ "$(psql_do "SELECT 1 FROM pg_database WHERE datname = '$DB'")" != 1 ]; then
    log "creating database $DB"
    psql_do "CREATE DATABASE \"$DB\""
fi

echo "export CALIB_TEST_POSTGRES_URL=postgresql+psycopg2://$SUPERUSER:$PASSWORD@127.0.0.1:$PORT/$DB"
