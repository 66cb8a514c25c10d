#!/usr/bin/env bash
# Start a throw-away PostgreSQL server on 127.0.0.1 for the tests; prints the URL.
# Installs the server from Debian's packages if it is missing. initdb and postgres
# refuse to run as root, so they run as the postgres user.
set -euo pipefail
PORT="${DELTA_PG_PORT:-54329}"
find_bin() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1; }
PGBIN="$(find_bin)"
if [ -z "$PGBIN" ] || [ ! -x "$PGBIN/initdb" ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null
  apt-get install -y -qq postgresql >/dev/null
  PGBIN="$(find_bin)"
fi
id postgres >/dev/null 2>&1 || useradd --system --home /var/lib/postgresql postgres
PGDATA="$(mktemp -d /tmp/delta-pg.XXXXXX)"
chown postgres "$PGDATA"
runuser -u postgres -- "$PGBIN/initdb" -D "$PGDATA/data" -A trust -U postgres >/dev/null
runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGDATA/data" -l "$PGDATA/log" -w \
  -o "-c listen_addresses=127.0.0.1 -p $PORT -k $PGDATA -c max_connections=200" start >/dev/null
runuser -u postgres -- "$PGBIN/psql" -q -h 127.0.0.1 -p "$PORT" -U postgres \
  -c "CREATE ROLE delta LOGIN" -c "CREATE DATABASE delta_test OWNER delta" >/dev/null
# A role that must give its password (scram-sha-256), for tests/test_secrets.py: it derives this role's URL
# from the one printed below (same host and port). pg_hba.conf takes the first line that matches, so the
# role's line goes first; every other connection stays on initdb's trust lines.
runuser -u postgres -- "$PGBIN/psql" -q -h 127.0.0.1 -p "$PORT" -U postgres \
  -c "SET password_encryption = 'scram-sha-256'" -c "CREATE ROLE delta_pw LOGIN PASSWORD 'S3cr3t-Delta-Pw'" \
  -c "CREATE DATABASE delta_pw_test OWNER delta_pw" >/dev/null
runuser -u postgres -- sed -i '1i host delta_pw_test delta_pw 127.0.0.1/32 scram-sha-256' "$PGDATA/data/pg_hba.conf"
runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGDATA/data" reload >/dev/null
echo "$PGBIN $PGDATA postgresql://delta@127.0.0.1:$PORT/delta_test"
