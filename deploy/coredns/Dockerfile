# CoreDNS for the registry's zones. Stage 1 builds the slim CoreDNS from the repository's Go
# module (dns/src/openflame/dns/gobuild: only the plugins the Corefile uses, go.sum-pinned) with
# the flags of `openflame dns build` (CGO_ENABLED=0, -trimpath -buildvcs=false -ldflags "-s -w"):
# with the same Go toolchain the binary is byte for byte the one `openflame dns build` makes
# (tests/deploy/test_stack.py checks it). Stage 2 is Python with openflame-dns, because the
# entrypoint renders the Corefile with the part's own renderer (`openflame dns serve
# --print-corefile`) from the zone files present at start, then execs CoreDNS as PID 1.
# Build context: the repository root (compose.yaml sets it); ignore files: Dockerfile.dockerignore
# (BuildKit) and the root .dockerignore (the classic builder).
# GO_IMAGE / PYTHON_IMAGE: the public images, or local stand-ins (deploy/base-images.sh).
# CoreDNS v1.15.0's go.mod needs Go >= 1.26.
ARG GO_IMAGE=golang:1.26-bookworm
ARG PYTHON_IMAGE=python:3.11-slim

FROM ${GO_IMAGE} AS coredns
WORKDIR /src
COPY dns/src/openflame/dns/gobuild/go.mod dns/src/openflame/dns/gobuild/go.sum ./
RUN go mod download
# main.go and the project's plugins (plugin/ofzones, plugin/dohfront; their tests and fuzz corpus
# come along and change nothing in the binary).
COPY dns/src/openflame/dns/gobuild/ ./
RUN CGO_ENABLED=0 go build -trimpath -buildvcs=false -ldflags "-s -w" -o /out/coredns . \
 && /out/coredns -version

FROM ${PYTHON_IMAGE} AS venv
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY deploy/server/ deploy/server/
COPY dns/ dns/
RUN python3 -m venv /opt/openflame/venv \
 && /opt/openflame/venv/bin/pip install -q -c constraints.txt ./client-sdk ./deploy/server ./dns \
 && /opt/openflame/venv/bin/pip uninstall -q -y pip setuptools \
 && find /opt/openflame/venv -depth -type d \( -name tests -o -name test \) -path '*/site-packages/*' \
        ! -path '*/openflame/*' -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/openflame/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
RUN groupadd --system --gid 10001 openflame \
 && useradd --system --uid 10001 --gid openflame --no-create-home --shell /usr/sbin/nologin openflame \
 && install -d -o openflame -g openflame /var/lib/openflame/zones /var/lib/openflame/dnskeys
COPY --from=venv /opt/openflame/venv /opt/openflame/venv
RUN openflame dns --help >/dev/null && python -c "import openflame.dns.coredns, dns.query"
COPY --from=coredns /out/coredns /usr/local/bin/coredns
COPY deploy/coredns/entrypoint.sh /opt/openflame/entrypoint.sh
COPY deploy/healthcheck.py /opt/openflame/healthcheck.py

# OPENFLAME_COREDNS: `openflame dns` uses this binary instead of building one.
ENV OPENFLAME_COREDNS=/usr/local/bin/coredns \
    OPENFLAME_DNS_CONFIG=/etc/openflame/dns.toml

WORKDIR /var/lib/openflame
USER openflame
# DNS on an unprivileged port (compose publishes it as 53), CoreDNS's ready plugin on 8181.
EXPOSE 1053/udp 1053/tcp 8181/tcp
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "/opt/openflame/healthcheck.py", "dns", "--port", "1053", "--ready-port", "8181"]
ENTRYPOINT ["sh", "/opt/openflame/entrypoint.sh"]
CMD ["openflame", "dns", "serve", "--zones", "/var/lib/openflame/zones", "--bind", "0.0.0.0", "--port", "1053", "--ready-port", "8181", "--reload", "2s"]
