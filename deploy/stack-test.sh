#!/usr/bin/env bash
# `make deploy-test`: the compose stack end to end (tests/deploy/test_stack.py).
#
# Starts a Docker daemon when none answers (plain `dockerd`, log in out/deploy-test/dockerd.log)
# and stops it again at the end, whatever happened; a daemon that was already running is left
# alone. Docker Engine and Compose must be installed (deploy/docker-setup.sh does it). The test
# itself builds the base images (deploy/base-images.sh) and the images, and tears its compose
# project down; the EXIT trap here removes whatever of that project a killed test left.
# Environment: PYTEST_ARGS (extra pytest arguments), VENV (default .venv).
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PROJECT=openflame-e2e
out=out/deploy-test
mkdir -p "$out"
say() { echo "deploy-test: $*" >&2; }

started=""
cleanup() {
    rc=$?
    if docker info >/dev/null 2>&1; then
        ids=$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT")
        [ -n "$ids" ] && { say "removing left-over containers of $PROJECT"; docker rm -f $ids >/dev/null; }
        vols=$(docker volume ls -q --filter "label=com.docker.compose.project=$PROJECT")
        [ -n "$vols" ] && docker volume rm $vols >/dev/null
        nets=$(docker network ls -q --filter "label=com.docker.compose.project=$PROJECT")
        [ -n "$nets" ] && docker network rm $nets >/dev/null
    fi
    if [ -n "$started" ]; then
        say "stopping the dockerd this run started (pid $started)"
        kill "$started" 2>/dev/null || true
        for _ in $(seq 1 60); do kill -0 "$started" 2>/dev/null || break; sleep 0.5; done
        kill -0 "$started" 2>/dev/null && kill -9 "$started" 2>/dev/null
    fi
    exit $rc
}
trap cleanup EXIT

command -v docker >/dev/null && docker compose version >/dev/null 2>&1 || {
    say "Docker or Compose missing: run deploy/docker-setup.sh"
    exit 1
}
if ! docker info >/dev/null 2>&1; then
    command -v dockerd >/dev/null || { say "no dockerd: run deploy/docker-setup.sh"; exit 1; }
    t0=$(date +%s)
    dockerd --pidfile "$PWD/$out/dockerd.pid" >"$out/dockerd.log" 2>&1 &
    started=$!
    for _ in $(seq 1 120); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
    docker info >/dev/null 2>&1 || { say "dockerd did not come up:"; tail -20 "$out/dockerd.log" >&2; exit 1; }
    say "started dockerd (pid $started) in $(($(date +%s) - t0)) s"
fi

t0=$(date +%s)
set +e
OPENFLAME_DEPLOY_TEST=1 "$VENV/bin/python" -m pytest tests/deploy/test_stack.py -x -p no:cacheprovider -rA ${PYTEST_ARGS:-}
rc=$?
set -e
"$VENV/bin/python" - "$out/report.json" "$(($(date +%s) - t0))" <<'PY' || true
import json, sys
r = json.load(open(sys.argv[1]))
s, m = r["stages_s"], r["images_mb"]
print("summary: deploy-test " + ", ".join(f"{k} {v} s" for k, v in s.items())
      + f" (pytest {sys.argv[2]} s); images " + ", ".join(f"{k} {v} MB" for k, v in m.items()))
PY
exit $rc
