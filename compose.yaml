# OpenFLAME production deployment on one host: PostGIS, the registry, CoreDNS serving the
# registry's geohash zones, and one VPS node. See deploy/README.md and docs/registry.md ("Deploy
# with compose"): copy deploy/*.example to the names without .example, then
# `docker compose up -d --build --wait postgis registry coredns`, then `openflame registry init`
# inside the registry container.
#
# Start order (depends_on, condition service_healthy): postgis -> registry (healthy once it has
# published its first snapshot into the zones volume) -> coredns and node. depends_on only orders
# the start; afterwards each service runs on its own (`restart: unless-stopped`), so CoreDNS and
# the node keep serving while the registry is down.
#
# Variables (a project .env file beside this one, or the shell; defaults in brackets):
#   SETTINGS_DIR [./deploy]        where registry.env, postgis.env, node.env and dns.toml are
#   PUBLISH_ADDRESS [127.0.0.1]    host address the registry (8700) and the node (8080) are
#                                  published on: a TLS-terminating proxy on this host reaches them
#   DNS_ADDRESS [127.0.0.1]        host address CoreDNS is published on: set the public address
#   REGISTRY_PORT [8700], DNS_PORT [53], NODE_PORT [8080]   host ports
#   NODE_MAP [default]             the node's map bundle folder in the maps volume
#   PYTHON_IMAGE [python:3.11-slim], GO_IMAGE [golang:1.26-bookworm]   build bases
#   POSTGIS_IMAGE [postgis/postgis:16-3.5]   the database image
#   (deploy/base-images.sh prints local stand-ins for the three images when they cannot be pulled)
# Health checks probe every second during their start period on Docker Engine 25 or newer
# (start_interval); older engines wait one interval before the first probe.
# Tested end to end by `make deploy-test` (tests/deploy/test_stack.py); validated by tests/deploy.
name: openflame

services:
  postgis:
    image: ${POSTGIS_IMAGE:-postgis/postgis:16-3.5}
    restart: unless-stopped
    env_file:
      - path: ${SETTINGS_DIR:-./deploy}/postgis.env
        required: true
    volumes:
      - pgdata:/var/lib/postgresql/data
    # Not published on the host: only the registry reaches it, over the compose network.
    healthcheck:
      # -h 127.0.0.1: during first-start initialisation the server listens on its socket only,
      # so a TCP probe passes only once the real server is up.
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U \"$${POSTGRES_USER}\" -d \"$${POSTGRES_DB}\""]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 60s
      start_interval: 1s

  registry:
    build:
      context: .
      dockerfile: deploy/registry/Dockerfile
      # Base images: the Dockerfile's defaults unless set (deploy/base-images.sh).
      args:
        - PYTHON_IMAGE
    image: openflame/registry:0.1.0
    restart: unless-stopped
    command: ["openflame", "registry", "serve"]
    env_file:
      - path: ${SETTINGS_DIR:-./deploy}/registry.env
        required: true
    environment:
      OPENFLAME_REGISTRY_HOST: 0.0.0.0
      OPENFLAME_REGISTRY_PORT: "8700"
      OPENFLAME_REGISTRY_DATA_DIR: /var/lib/openflame/registry
      OPENFLAME_REGISTRY_PUBLISHER: dns
      OPENFLAME_DNS_CONFIG: /etc/openflame/dns.toml
    configs:
      - source: dns-settings
        target: /etc/openflame/dns.toml
    volumes:
      - registry-data:/var/lib/openflame/registry
      - zones:/var/lib/openflame/zones
      # Read-write although the registry only reads the keys: whichever service mounts an empty
      # volume first gives it the image's ownership (uid 10001), and coredns writes keys here.
      - dnskeys:/var/lib/openflame/dnskeys
    ports:
      - "${PUBLISH_ADDRESS:-127.0.0.1}:${REGISTRY_PORT:-8700}:8700"
    depends_on:
      postgis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/openflame/healthcheck.py", "registry"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 30s
      start_interval: 1s

  coredns:
    build:
      context: .
      dockerfile: deploy/coredns/Dockerfile
      # Base images: the Dockerfile's defaults unless set (deploy/base-images.sh).
      args:
        - GO_IMAGE
        - PYTHON_IMAGE
    image: openflame/coredns:0.1.0
    restart: unless-stopped
    # The entrypoint renders the Corefile with `openflame dns serve ... --print-corefile` and execs
    # CoreDNS. For DNSSEC add "--keys", "/var/lib/openflame/dnskeys"; for secondaries
    # "--transfer-to", "ADDR" (repeatable); "--log" logs every query.
    command:
      - openflame
      - dns
      - serve
      - --zones
      - /var/lib/openflame/zones
      - --bind
      - 0.0.0.0
      - --port
      - "1053"
      - --ready-port
      - "8181"
      - --reload
      - 2s
    environment:
      OPENFLAME_DNS_CONFIG: /etc/openflame/dns.toml
      OPENFLAME_COREDNS: /usr/local/bin/coredns
    configs:
      - source: dns-settings
        target: /etc/openflame/dns.toml
    volumes:
      - zones:/var/lib/openflame/zones:ro
      - dnskeys:/var/lib/openflame/dnskeys
    ports:
      - "${DNS_ADDRESS:-127.0.0.1}:${DNS_PORT:-53}:1053/udp"
      - "${DNS_ADDRESS:-127.0.0.1}:${DNS_PORT:-53}:1053/tcp"
    depends_on:
      registry:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/openflame/healthcheck.py", "dns", "--port", "1053", "--ready-port", "8181"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 20s
      start_interval: 1s

  node:
    build:
      context: .
      dockerfile: deploy/node/Dockerfile
      # Base images: the Dockerfile's defaults unless set (deploy/base-images.sh).
      args:
        - PYTHON_IMAGE
    image: openflame/node:0.1.0
    restart: unless-stopped
    # NODE_MAP: the bundle's folder in the maps volume (shell variable or a project .env file).
    command: ["openflame", "node", "serve", "--map", "/maps/${NODE_MAP:-default}"]
    env_file:
      - path: ${SETTINGS_DIR:-./deploy}/node.env
        required: true
    environment:
      OPENFLAME_NODE_HOST: 0.0.0.0
      OPENFLAME_NODE_PORT: "8080"
      OPENFLAME_MODELS: /models
    volumes:
      - maps:/maps
      - models:/models:ro
      - node-data:/var/lib/openflame/node
    ports:
      - "${PUBLISH_ADDRESS:-127.0.0.1}:${NODE_PORT:-8080}:8080"
    depends_on:
      registry:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/openflame/healthcheck.py", "node"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 120s
      start_interval: 1s

configs:
  dns-settings:
    file: ${SETTINGS_DIR:-./deploy}/dns.toml

volumes:
  pgdata: {}
  registry-data: {}
  zones: {}
  dnskeys: {}
  maps: {}
  models: {}
  node-data: {}
