#!/bin/sh
# Entrypoint of the coredns image (deploy/coredns/Dockerfile).
#
#   entrypoint.sh openflame dns serve --zones DIR [serve flags...]
#       1. if DIR holds no openflame zone files yet, write the zones of an empty published set
#          (`openflame dns init`, settings from $OPENFLAME_DNS_CONFIG); the registry's `dns`
#          publisher overwrites them with its first snapshot;
#       2. render the Corefile with the DNS part's own renderer
#          (`openflame dns serve ... --print-corefile`): the ofzones plugin on the zone directory;
#       3. exec CoreDNS ($OPENFLAME_COREDNS) on it in the foreground, as PID 1, so that
#          `docker stop` reaches CoreDNS directly.
#   entrypoint.sh ANY OTHER COMMAND
#       runs it as is (e.g. `openflame dns keygen --keys /var/lib/openflame/dnskeys`).
#
# ofzones serves every zone file the publisher writes in DIR (the apex, the 1 024 shards, the
# version-1 instance zone, minus delegated prefixes) and rereads the directory at every reload,
# so a changed zone set needs no restart of this container. Environment: OPENFLAME_DNS_CONFIG, OPENFLAME_COREDNS, COREFILE (default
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
