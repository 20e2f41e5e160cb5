# One OpenFLAME VPS node: `openflame node serve --map /maps/<name>`, settings from OPENFLAME_NODE_*
# variables. Map bundles live in the maps volume (build them with `openflame node build` inside
# this image, or copy a bundle in); ONNX model files (only for the sift-gem and xfeat
# configurations) in the models volume ($OPENFLAME_MODELS).
# Build context: the repository root (compose.yaml sets it); ignore file: Dockerfile.dockerignore.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# OpenMP and GLib runtime libraries that the pycolmap, onnxruntime and OpenCV wheels load.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10002 openflame-node \
 && useradd --system --uid 10002 --gid openflame-node --no-create-home --shell /usr/sbin/nologin openflame-node

WORKDIR /opt/openflame/src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY vps-node/ vps-node/
# openflame-sdk is pinned by constraints.txt; pycolmap, onnxruntime and OpenCV are not (yet).
RUN pip install -c constraints.txt ./client-sdk ./vps-node \
 && rm -rf /opt/openflame/src \
 && install -d -o openflame-node -g openflame-node /maps /models /var/lib/openflame/node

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
