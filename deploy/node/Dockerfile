# One OpenFLAME VPS node: `openflame node serve --map /maps/<name>`, settings from OPENFLAME_NODE_*
# variables. Map bundles live in the maps volume (build them with `openflame node build` inside
# this image, or copy a bundle in); ONNX model files (only for the sift-gem and xfeat
# configurations) in the models volume ($OPENFLAME_MODELS).
# Build context: the repository root (compose.yaml sets it); ignore files: Dockerfile.dockerignore
# (BuildKit) and the root .dockerignore (the classic builder).
# PYTHON_IMAGE: python:3.11-slim, or a local stand-in (deploy/base-images.sh).
ARG PYTHON_IMAGE=python:3.11-slim

# Stage 1: the node's pages (vps-node/web), built with Debian's Node and npm (bookworm: Node 18, npm 9;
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
COPY vps-node/web/ vps-node/web/
RUN npm run build -w vps-node/web && test -f vps-node/src/openflame/node/pages/index.html

# Stage 2: a virtual environment with client-sdk, deploy/server and vps-node, every version pinned by the
# repository's constraints.txt (pycolmap, onnxruntime and OpenCV included), so that map bundles
# built by the set-up's environment load here. Only the environment reaches the image.
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY deploy/server/ deploy/server/
COPY vps-node/ vps-node/
# The built pages into the package data (pyproject package-data: pages/*), before pip installs it.
COPY --from=pages /src/vps-node/src/openflame/node/pages/ vps-node/src/openflame/node/pages/
RUN python3 -m venv /opt/openflame/venv \
 && /opt/openflame/venv/bin/pip install -q -c constraints.txt ./client-sdk ./deploy/server ./vps-node \
 && /opt/openflame/venv/bin/pip uninstall -q -y pip setuptools \
 && find /opt/openflame/venv -depth -type d \( -name tests -o -name test \) -path '*/site-packages/*' \
        ! -path '*/openflame/*' -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/openflame/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
# OpenMP runtime that the onnxruntime and pycolmap wheels load.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
 && groupadd --system --gid 10002 openflame-node \
 && useradd --system --uid 10002 --gid openflame-node --no-create-home --shell /usr/sbin/nologin openflame-node \
 && install -d -o openflame-node -g openflame-node /maps /models /var/lib/openflame/node
COPY --from=build /opt/openflame/venv /opt/openflame/venv
RUN openflame node --help >/dev/null && python -c "import pycolmap, onnxruntime, cv2, openflame.node.server"
COPY deploy/healthcheck.py /opt/openflame/healthcheck.py

ENV OPENFLAME_NODE_HOST=0.0.0.0 \
    OPENFLAME_NODE_PORT=8080 \
    OPENFLAME_MODELS=/models

WORKDIR /var/lib/openflame/node
USER openflame-node
EXPOSE 8080
# Loading a map (and the ONNX models) takes a while: a generous start period.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/opt/openflame/healthcheck.py", "node"]
CMD ["openflame", "node", "serve", "--map", "/maps/default"]
