#!/bin/sh
# Entrypoint of the coredns image (deploy/coredns/Dockerfile).
#
#   entrypoint.sh openflame dns serve --zones DIR [serve flags...]
#       1. if DIR holds no openflame zone files yet, write the zones of an empty published set
#          (`openflame dns init`, settings from $OPENFLAME_DNS_CONFIG); the registry's `dns`
#          publisher overwrites them with its first snapshot;
#       2. render the Corefile with the DNS part's own renderer
#          (`openflame dns serve ... --print-corefile`): one server block per zone file found;
#       3. exec CoreDNS ($OPENFLAME_COREDNS) on it in the foreground, as PID 1, so that
#          `docker stop` reaches CoreDNS directly.
#   entrypoint.sh ANY OTHER COMMAND
#       runs it as is (e.g. `openflame dns keygen --keys /var/lib/openflame/dnskeys`).
#
# The set of zones is fixed when the Corefile is rendered, i.e. at container start: the apex,
# the instance zone _openflame._tcp.<apex> and the 32 geohash shards <g>.<apex> (minus any
# one-character prefix delegated in the DNS settings). Restart the container after changing the
# DNS settings. Environment: OPENFLAME_DNS_CONFIG, OPENFLAME_COREDNS, COREFILE (default
# /tmp/Corefile).
set -eu

if [ "$#" -lt 3 ] || [ "$1" != "openflame" ] || [ "$2" != "dns" ] || [ "$3" != "serve" ]; then
    exec "$@"
fi

zones=""
prev=""
for arg in "$@"; do
    case "$arg" in
        --zones=*) zones=${arg#--zones=} ;;
        *) if [ "$prev" = "--zones" ]; then zones=$arg; fi ;;
    esac
    prev=$arg
done
if [ -z "$zones" ]; then
    echo "entrypoint: 'openflame dns serve' needs --zones DIR" >&2
    exit 2
fi

coredns=${OPENFLAME_COREDNS:-/usr/local/bin/coredns}
corefile=${COREFILE:-/tmp/Corefile}

mkdir -p "$zones"
# `dns init` leaves a directory that already holds zones untouched.
openflame dns init --zones "$zones"

"$@" --print-corefile >"$corefile.tmp"
mv "$corefile.tmp" "$corefile"
echo "entrypoint: serving $(grep -c '^[^ #(].*:[0-9]* {$' "$corefile") zones from $zones with $coredns" >&2
exec "$coredns" -conf "$corefile"
