# The OpenFLAME registry (control plane): `openflame registry serve`, settings from
# OPENFLAME_REGISTRY_* variables, zone files published through the `dns` publisher plug-in
# (openflame-dns) into the shared zones volume that the coredns service serves.
# Build context: the repository root (compose.yaml sets it); ignore files: Dockerfile.dockerignore
# (BuildKit) and the root .dockerignore (the classic builder).
# PYTHON_IMAGE: python:3.11-slim, or a local stand-in (deploy/base-images.sh).
ARG PYTHON_IMAGE=python:3.11-slim

# Stage 1: the registry explorer (registry/web), built with Debian's Node and npm (bookworm: Node 18, npm 9;
# docs/decisions.md) from the repository's one lockfile, only the page build's packages (--omit=dev:
# no SDK test, docs or browser tooling). Only the built folder leaves this stage.
FROM ${PYTHON_IMAGE} AS pages
RUN apt-get update \
 && apt-get install -y --no-install-recommends nodejs npm \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
# Node's own CA list does not hold the certificates the base trusts besides (deploy/base-images.sh).
ENV NODE_EXTRA_CA_CERTS=/etc/ssl/certs/ca-certificates.crt npm_config_update_notifier=false
WORKDIR /src
COPY package.json package-lock.json ./
COPY client-sdk/ts/package.json client-sdk/ts/
COPY client-sdk/web-common/package.json client-sdk/web-common/
COPY vps-node/web/package.json vps-node/web/
COPY registry/web/package.json registry/web/
RUN npm ci --omit=dev --no-audit --no-fund --loglevel=error
COPY client-sdk/ts/src/ client-sdk/ts/src/
COPY client-sdk/web-common/ client-sdk/web-common/
COPY registry/web/ registry/web/
RUN npm run build -w registry/web && test -f registry/src/openflame/registry/pages/index.html

# Stage 2: a virtual environment with the three parts, pinned by the repository's constraints.txt
# (the versions the tests run with). Only the environment reaches the image, not the sources.
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY deploy/server/ deploy/server/
COPY registry/ registry/
# The built pages into the package data (pyproject package-data: pages/*), before pip installs it.
COPY --from=pages /src/registry/src/openflame/registry/pages/ registry/src/openflame/registry/pages/
COPY dns/ dns/
RUN python3 -m venv /opt/openflame/venv \
 && /opt/openflame/venv/bin/pip install -q -c constraints.txt ./client-sdk ./deploy/server ./registry ./dns \
 && /opt/openflame/venv/bin/pip uninstall -q -y pip setuptools \
 && find /opt/openflame/venv -depth -type d \( -name tests -o -name test \) -path '*/site-packages/*' \
        ! -path '*/openflame/*' -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/openflame/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
# One unprivileged user with the same uid in the registry and coredns images: both read and
# write the zones and DNSSEC key volumes.
RUN groupadd --system --gid 10001 openflame \
 && useradd --system --uid 10001 --gid openflame --no-create-home --shell /usr/sbin/nologin openflame \
 && install -d -o openflame -g openflame /var/lib/openflame/registry /var/lib/openflame/zones /var/lib/openflame/dnskeys
COPY --from=build /opt/openflame/venv /opt/openflame/venv
RUN openflame registry --help >/dev/null && python -c "import openflame.registry.api, openflame.dns.zones"
COPY deploy/healthcheck.py /opt/openflame/healthcheck.py

# Paths match the volumes in compose.yaml; an empty named volume takes over this ownership.
ENV OPENFLAME_REGISTRY_HOST=0.0.0.0 \
    OPENFLAME_REGISTRY_PORT=8700 \
    OPENFLAME_REGISTRY_DATA_DIR=/var/lib/openflame/registry \
    OPENFLAME_DNS_CONFIG=/etc/openflame/dns.toml

WORKDIR /var/lib/openflame
USER openflame
EXPOSE 8700
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/opt/openflame/healthcheck.py", "registry"]
CMD ["openflame", "registry", "serve"]
