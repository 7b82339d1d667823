# Sourced by .ci/run (bash, set -euo pipefail, as root on Debian): start a throwaway
# PostgreSQL server on loopback and export its URL for the store tests
# (EXPERTPID_TEST_POSTGRES_URL). The server and its files go away when .ci/run exits.

if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  apt-get update
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql
fi
_pg_bin="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)"
_pg_dir="$(mktemp -d /tmp/expertpid-pg.XXXXXX)"
chown postgres: "$_pg_dir"
# A free port on loopback: bind to port 0 and ask the kernel which one it chose.
_pg_port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
runuser -u postgres -- "$_pg_bin/initdb" -D "$_pg_dir/data" -A trust -U postgres >/dev/null
runuser -u postgres -- "$_pg_bin/pg_ctl" -D "$_pg_dir/data" -l "$_pg_dir/server.log" -w \
  -o "-c listen_addresses=127.0.0.1 -c port=$_pg_port -c unix_socket_directories=$_pg_dir" \
  start >/dev/null
runuser -u postgres -- "$_pg_bin/createdb" -h 127.0.0.1 -p "$_pg_port" -U postgres expertpid_test
export EXPERTPID_TEST_POSTGRES_URL="postgresql://postgres@127.0.0.1:$_pg_port/expertpid_test"
echo "PostgreSQL for the tests: $EXPERTPID_TEST_POSTGRES_URL"

_expertpid_pg_stop() {
  runuser -u postgres -- "$_pg_bin/pg_ctl" -D "$_pg_dir/data" -m fast -w stop >/dev/null || true
  rm -rf "$_pg_dir"
}
trap _expertpid_pg_stop EXIT
