#!/usr/bin/env bash
# Docker Engine and Compose for `make deploy-test` (and .ci/run), installed only when missing:
#   - the engine (dockerd, containerd, runc) and debootstrap from Debian's packages
#     (`apt-get install docker.io debootstrap`); the daemon itself is started by
#     deploy/stack-test.sh, which also stops it again;
#   - Compose v2.24 or newer as a Docker CLI plugin: Debian's docker-compose (1.29) cannot read
#     compose.yaml (env_file with path/required, top-level name), so Compose $COMPOSE_VERSION is
#     built from its Go module (`go install ...@version` refuses the module's exclude lines, so a
#     throwaway module requires it) into ~/.docker/cli-plugins/docker-compose ($DOCKER_CONFIG).
# What is kept between runs is only what is rebuilt when missing or of another version: the
# Compose binary, and Go's own module and build caches.
set -euo pipefail

COMPOSE_VERSION=${COMPOSE_VERSION:-v5.6.0}
plugin_dir=${DOCKER_CONFIG:-$HOME/.docker}/cli-plugins
say() { echo "docker-setup: $*" >&2; }

if ! command -v dockerd >/dev/null || ! command -v docker >/dev/null || ! command -v debootstrap >/dev/null; then
    [ "$(id -u)" = 0 ] || { say "not root: install docker.io and debootstrap yourself"; exit 1; }
    t0=$(date +%s)
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker.io debootstrap >/dev/null
    say "installed docker.io and debootstrap in $(($(date +%s) - t0)) s"
fi

have=$(docker compose version --short 2>/dev/null || true)
if [ "${have#v}" != "${COMPOSE_VERSION#v}" ]; then
    command -v go >/dev/null || { say "Compose is missing and so is Go (needed to build it)"; exit 1; }
    t0=$(date +%s)
    mod=$(mktemp -d /tmp/openflame-compose.XXXXXX)
    trap 'rm -rf "$mod"' EXIT
    printf 'module openflame.invalid/compose-build\n\ngo 1.26\n' >"$mod/go.mod"
    mkdir -p "$plugin_dir"
    (
        cd "$mod"
        # `go get` of the command's package records the checksums of everything it imports.
        go get "github.com/docker/compose/v5/cmd@$COMPOSE_VERSION" 2>"$mod/get.log" || { cat "$mod/get.log" >&2; exit 1; }
        go build -trimpath -ldflags "-s -w -X github.com/docker/compose/v5/internal.Version=$COMPOSE_VERSION" \
            -o "$plugin_dir/docker-compose.tmp" github.com/docker/compose/v5/cmd
    )
    mv "$plugin_dir/docker-compose.tmp" "$plugin_dir/docker-compose"
    say "built Compose $COMPOSE_VERSION (was: ${have:-none}) in $(($(date +%s) - t0)) s"
fi
docker compose version >&2
