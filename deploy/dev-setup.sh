#!/usr/bin/env bash
# One-time developer/CI set-up: system packages the tests need, a venv, every part installed.
# Idempotent. Usage: deploy/dev-setup.sh   (env: PYTHON=python3.11, VENV=.venv)
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
# Debian packages the test suite needs: PostgreSQL + PostGIS (the registry's production backend,
# which the tests start as a throwaway cluster on a spare loopback port); unbound, the validating
# resolver the DNSSEC test runs in front of CoreDNS (its own instance on a high port, never the
# system's); dnsperf, the load generator of `make bench-dns`; BIND's tools (named-checkzone,
# dnssec-verify; bind9-utils has no daemon), which the DNS tests run on the publisher's zone files;
# Debian's Chromium, which the TypeScript SDK's browser tests and the page tests drive headless
# (playwright-core); ffmpeg (libx265), with which the Stray Scanner import test writes rgb.mp4 as
# the app does (HEVC; OpenCV's own FFmpeg can decode HEVC but not encode it); NSD and Knot
# (knot-dnsutils: kdig), the authoritative servers that the DNS tests compare ofzones with and run
# as secondaries of it (their own instances on high ports).
APT_PACKAGES=(postgresql-15 postgresql-15-postgis-3 unbound dnsperf bind9-utils chromium ffmpeg nsd knot knot-dnsutils)

log() { printf '[setup] %s\n' "$*" >&2; }

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  log "need Python 3.11 or newer as \$PYTHON (found: $("$PYTHON" --version 2>&1 || echo none))"
  exit 1
fi

if ((${#APT_PACKAGES[@]})); then
  missing=()
  for p in "${APT_PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  if ((${#missing[@]})); then
    if [[ $(id -u) -ne 0 ]]; then
      log "missing Debian packages: ${missing[*]} (run as root, or: sudo apt-get install ${missing[*]})"
      exit 1
    fi
    log "installing ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
    # The tests start NSD and Knot themselves; the packages' system services (port 53) are not
    # wanted where this set-up installed them (a machine without systemd never starts them).
    for svc in nsd knot; do
      if [[ " ${missing[*]} " == *" $svc "* ]] && command -v systemctl >/dev/null 2>&1 && [[ -d /run/systemd/system ]]; then
        systemctl disable --now "$svc" >/dev/null 2>&1 || true
      fi
    done
  fi
fi

if [[ ! -x $VENV/bin/python ]]; then
  log "creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
log "installing Python packages (pinned by constraints.txt)"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -c constraints.txt \
  -e client-sdk -e deploy/server -e registry -e dns -e vps-node -e deploy/testbed -r requirements-dev.txt
log "done: $("$VENV/bin/openflame" --help >/dev/null && echo 'openflame command ready')"
# DNS part: the slim CoreDNS, built once per machine into ~/.cache/openflame (needs Go >= 1.26).
"$VENV/bin/openflame" dns build >/dev/null || log "CoreDNS build failed (see above): the DNS tests will fail"
# DNS over HTTPS for browsers on this machine: a self-signed certificate for localhost, made once
# (openflame dns serve --doh-local-cert uses it; production uses the operator's own, docs/dns.md).
"$VENV/bin/openflame" dns local-cert >/dev/null || log "could not make the local DoH certificate"
# The Node workspaces (root package.json: the TypeScript SDK, the pages' shared code, the node
# page, the registry explorer): their packages, exactly as the one lockfile (package-lock.json) says.
if ! command -v npm >/dev/null; then
  log "npm (Node 20) is missing: the TypeScript SDK's tests will fail (install Node 20 and npm)"
elif [[ ! -f node_modules/.package-lock.json || package-lock.json -nt node_modules/.package-lock.json ]]; then
  log "installing the Node workspaces' packages (npm ci at the repository root)"
  npm ci --no-audit --no-fund --loglevel=error
fi
# The SDK and every page (npm run build at the root): the node page and the explorer into their
# parts' package data (vps-node/src/openflame/node/pages, registry/src/openflame/registry/pages),
# the AR verifier and the benchmark viewer into client-sdk/ts/dist/web; the page tests build them
# again from the sources they test.
if [[ -d node_modules ]]; then
  log "building the SDK and the web pages (npm run build at the repository root)"
  npm run --silent build >/dev/null ||
    log "the web pages did not build (see above): the node page and the explorer answer 503"
fi
