#!/usr/bin/env bash
# Base images for the OpenFLAME Dockerfiles, for hosts that cannot pull the public ones.
#
#   deploy/base-images.sh            print the build arguments to use, one NAME=IMAGE a line:
#                                    the public default where it is present or can be pulled,
#                                    else a local image built here from Debian packages
#   eval "$(deploy/base-images.sh)"; export PYTHON_IMAGE GO_IMAGE POSTGIS_IMAGE
#                                    then `docker compose build` / `up` uses them
#   deploy/base-images.sh --local    always use (and if missing build) the local images
#
# The Dockerfiles' defaults and compose.yaml's POSTGIS_IMAGE default are the public images:
#   PYTHON_IMAGE   python:3.11-slim       the registry, coredns and node images
#   GO_IMAGE       golang:1.26-bookworm   the CoreDNS build stage
#   POSTGIS_IMAGE  postgis/postgis:16-3.5 the database
# The local stand-ins (built once, then reused while present; `docker image rm` them to rebuild):
#   openflame-local/debian:bookworm-slim  `debootstrap --variant=minbase bookworm`, docs, man
#                                         pages and locales left out (as Debian's slim images do),
#                                         imported with `docker import`
#   openflame-local/python:3.11-bookworm  that + Debian's python3 (3.11) and python3-venv
#   openflame-local/golang:1.26-bookworm  that + this host's Go toolchain (Debian has no Go 1.26;
#                                         `openflame dns build` uses the same toolchain here)
#   openflame-local/postgis:15-3.3        deploy/postgis/Dockerfile: Debian's postgresql-15 +
#                                         postgis 3.3 behind an entrypoint with the public
#                                         image's interface (POSTGRES_USER/PASSWORD/DB, PGDATA,
#                                         the postgis extension in POSTGRES_DB); not data-compatible
#                                         with postgis/postgis:16 (another PostgreSQL major)
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian); EXTRA_CA_DIR (default
# /usr/local/share/ca-certificates: the host's own added CA certificates, *.crt, which the local
# bases trust besides Debian's; what the host trusts for PyPI and the Go proxy, the builds need).
# Needs root (debootstrap), Docker, debootstrap (installed with apt-get when missing) and, for
# the Go image, Go >= 1.26 on PATH. Progress goes to stderr, the NAME=IMAGE lines to stdout.
set -euo pipefail
cd "$(dirname "$0")/.."

LOCAL=0
[ "${1:-}" = "--local" ] && LOCAL=1
SUITE=bookworm
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
EXTRA_CA_DIR=${EXTRA_CA_DIR:-/usr/local/share/ca-certificates}
DEBIAN_LOCAL=openflame-local/debian:bookworm-slim
PYTHON_LOCAL=openflame-local/python:3.11-bookworm
GO_LOCAL=openflame-local/golang:1.26-bookworm
POSTGIS_LOCAL=openflame-local/postgis:15-3.3

say() { echo "base-images: $*" >&2; }
have() { docker image inspect "$1" >/dev/null 2>&1; }
# The public image when present or pullable (a pull that cannot reach its registry fails at once).
usable() {
    [ "$LOCAL" = 1 ] && return 1
    have "$1" && return 0
    say "pulling $1"
    timeout 600 docker pull -q "$1" >/dev/null 2>&1
}

debian_local() {
    have "$DEBIAN_LOCAL" && return 0
    command -v debootstrap >/dev/null || {
        say "installing debootstrap"
        apt-get install -y -qq debootstrap >/dev/null
    }
    local dir t0
    dir=$(mktemp -d /tmp/openflame-rootfs.XXXXXX)
    t0=$(date +%s)
    say "debootstrap --variant=minbase $SUITE into $dir"
    debootstrap --variant=minbase --include=ca-certificates "$SUITE" "$dir" "$MIRROR" >"$dir.log" 2>&1 || {
        tail -20 "$dir.log" >&2
        rm -rf "$dir" "$dir.log"
        return 1
    }
    # As Debian's slim images: no docs, man pages or locales, now or in later apt installs.
    cat >"$dir/etc/dpkg/dpkg.cfg.d/openflame-slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
path-exclude /usr/share/lintian/*
EOF
    cat >"$dir/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb http://deb.debian.org/debian-security $SUITE-security main
EOF
    echo 'APT::Install-Recommends "false";' >"$dir/etc/apt/apt.conf.d/90openflame-no-recommends"
    # The certificate authorities this host added to Debian's (a TLS-intercepting egress proxy's,
    # a company CA): without them pip and `go mod download` in the builds fail verification.
    if ls "$EXTRA_CA_DIR"/*.crt >/dev/null 2>&1; then
        cp "$EXTRA_CA_DIR"/*.crt "$dir/usr/local/share/ca-certificates/"
        chroot "$dir" update-ca-certificates >/dev/null 2>&1
        say "trusting $(ls "$EXTRA_CA_DIR"/*.crt | wc -l) extra CA certificate(s) from $EXTRA_CA_DIR"
    fi
    find "$dir/usr/share/doc" -mindepth 2 ! -name copyright -delete 2>/dev/null || true
    find "$dir/usr/share/doc" -mindepth 1 -type d -empty -delete 2>/dev/null || true
    rm -rf "$dir"/usr/share/man/* "$dir"/usr/share/info/* "$dir"/var/cache/apt/*.bin \
        "$dir"/var/cache/apt/archives/*.deb "$dir"/var/lib/apt/lists/* "$dir"/var/log/*.log
    find "$dir/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +
    tar -C "$dir" --numeric-owner -c . | docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["bash"]' - "$DEBIAN_LOCAL" >/dev/null
    rm -rf "$dir" "$dir.log"
    say "built $DEBIAN_LOCAL in $(($(date +%s) - t0)) s"
}

python_local() {
    have "$PYTHON_LOCAL" && return 0
    debian_local
    local t0
    t0=$(date +%s)
    docker build -q -t "$PYTHON_LOCAL" - >/dev/null <<EOF
FROM $DEBIAN_LOCAL
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \\
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
ENV LANG=C.UTF-8
CMD ["python3"]
EOF
    say "built $PYTHON_LOCAL in $(($(date +%s) - t0)) s"
}

go_local() {
    have "$GO_LOCAL" && return 0
    command -v go >/dev/null || { say "no Go on PATH: cannot make $GO_LOCAL"; return 1; }
    local goroot ver t0 ctx
    goroot=$(go env GOROOT)
    ver=$(go env GOVERSION)
    case "$ver" in go1.2[6-9]* | go1.[3-9]*) ;; *) say "Go $ver is older than 1.26 (CoreDNS v1.15 needs it)"; return 1 ;; esac
    debian_local
    t0=$(date +%s)
    ctx=$(mktemp -d /tmp/openflame-go.XXXXXX)
    # The toolchain without its own tests and docs (what a build reads is src/, pkg/, bin/).
    tar -C "$goroot" --exclude=./test --exclude=./doc --exclude=./api --exclude='*/testdata' -c . |
        (mkdir -p "$ctx/go" && tar -C "$ctx/go" -x)
    cat >"$ctx/Dockerfile" <<EOF
FROM $DEBIAN_LOCAL
COPY go /usr/local/go
ENV PATH=/usr/local/go/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \\
    GOTOOLCHAIN=local GOPATH=/go
EOF
    docker build -q -t "$GO_LOCAL" "$ctx" >/dev/null
    rm -rf "$ctx"
    say "built $GO_LOCAL ($ver) in $(($(date +%s) - t0)) s"
}

postgis_local() {
    have "$POSTGIS_LOCAL" && return 0
    debian_local
    local t0
    t0=$(date +%s)
    docker build -q --build-arg "DEBIAN_IMAGE=$DEBIAN_LOCAL" -t "$POSTGIS_LOCAL" deploy/postgis >/dev/null
    say "built $POSTGIS_LOCAL in $(($(date +%s) - t0)) s"
}

out=()
if usable python:3.11-slim; then out+=(PYTHON_IMAGE=python:3.11-slim); else python_local && out+=("PYTHON_IMAGE=$PYTHON_LOCAL"); fi
if usable golang:1.26-bookworm; then out+=(GO_IMAGE=golang:1.26-bookworm); else go_local && out+=("GO_IMAGE=$GO_LOCAL"); fi
if usable postgis/postgis:16-3.5; then out+=(POSTGIS_IMAGE=postgis/postgis:16-3.5); else postgis_local && out+=("POSTGIS_IMAGE=$POSTGIS_LOCAL"); fi
printf '%s\n' "${out[@]}"
