# CoreDNS for the registry's zones. Stage 1 builds the slim CoreDNS from the repository's Go
# module (dns/src/openflame/dns/gobuild: only the plugins the Corefile uses, go.sum-pinned),
# exactly as `openflame dns build` does. Stage 2 is Debian slim with Python and openflame-dns,
# because the entrypoint renders the Corefile with the part's own renderer
# (`openflame dns serve --print-corefile`) from the zone files present at start, then execs
# CoreDNS as PID 1.
# Build context: the repository root (compose.yaml sets it); ignore file: Dockerfile.dockerignore.

# CoreDNS v1.15.0's go.mod needs Go >= 1.26.
ARG GO_VERSION=1.26
FROM golang:${GO_VERSION} AS build
WORKDIR /src
COPY dns/src/openflame/dns/gobuild/go.mod dns/src/openflame/dns/gobuild/go.sum ./
RUN go mod download
COPY dns/src/openflame/dns/gobuild/main.go ./
RUN CGO_ENABLED=0 go build -trimpath -buildvcs=false -ldflags "-s -w" -o /out/coredns . \
 && /out/coredns -version

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN groupadd --system --gid 10001 openflame \
 && useradd --system --uid 10001 --gid openflame --no-create-home --shell /usr/sbin/nologin openflame

WORKDIR /opt/openflame/src
COPY constraints.txt ./
COPY client-sdk/ client-sdk/
COPY dns/ dns/
RUN pip install -c constraints.txt ./client-sdk ./dns \
 && rm -rf /opt/openflame/src \
 && install -d -o openflame -g openflame /var/lib/openflame/zones /var/lib/openflame/dnskeys

COPY --from=build /out/coredns /usr/local/bin/coredns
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
