# The OpenFLAME registry (control plane): `openflame registry serve`, settings from
# OPENFLAME_REGISTRY_* variables, zone files published through the `dns` publisher plug-in
# (openflame-dns) into the shared zones volume that the coredns service serves.
# Build context: the repository root (compose.yaml sets it); ignore file: Dockerfile.dockerignore.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# One unprivileged user with the same uid in the registry and coredns images: both read and
# write the zones and DNSSEC key volumes.
RUN groupadd --system --gid 10001 openflame \
 && useradd --system --uid 10001 --gid openflame --no-create-home --shell /usr/sbin/nologin openflame

WORKDIR /opt/openflame/src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY registry/ registry/
COPY dns/ dns/
# Versions pinned by the repository's constraints.txt (the same the tests run with).
RUN pip install -c constraints.txt ./client-sdk ./registry ./dns \
 && rm -rf /opt/openflame/src \
 && install -d -o openflame -g openflame /var/lib/openflame/registry /var/lib/openflame/zones /var/lib/openflame/dnskeys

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
