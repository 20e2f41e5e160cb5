"""Container health checks of the OpenFLAME services (compose.yaml runs them; so do tests/deploy natively).

    python healthcheck.py registry            GET /health on $OPENFLAME_REGISTRY_PORT: status ok, published once
    python healthcheck.py node                GET /health on $OPENFLAME_NODE_PORT: status ok (the map is loaded)
    python healthcheck.py dns --port P --ready-port R
                                              CoreDNS: /ready answers 200 and the apex (from the DNS settings,
                                              $OPENFLAME_DNS_CONFIG) answers its SOA over UDP

Exit status 0 = healthy, 1 = not healthy (one line on stderr says why). Only the standard
library, plus dnspython for ``dns`` (installed with openflame-dns).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.request


def _get_json(url: str, timeout: float) -> dict:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        if r.status != 200:
            raise RuntimeError(f"{url} answered {r.status}")
        return json.loads(r.read())


def check_registry(host: str, timeout: float) -> str:
    port = int(os.environ.get("OPENFLAME_REGISTRY_PORT", "8700"))
    body = _get_json(f"http://{host}:{port}/health", timeout)
    if body.get("status") != "ok":
        raise RuntimeError(f"registry status {body.get('status')!r}")
    publication = body.get("publication") or {}
    # Healthy only once the first snapshot reached the publisher: CoreDNS then finds the zones.
    if not publication.get("published"):
        raise RuntimeError(f"registry has not published yet (last error: {publication.get('last_error')})")
    return f"registry ok, generation {publication.get('generation')}, {publication.get('services')} services"


def check_node(host: str, timeout: float) -> str:
    port = int(os.environ.get("OPENFLAME_NODE_PORT", "8080"))
    body = _get_json(f"http://{host}:{port}/health", timeout)
    if body.get("status") != "ok":
        raise RuntimeError(f"node status {body.get('status')!r}")
    return f"node ok, map {(body.get('map') or {}).get('frame_id')}"


def check_dns(host: str, port: int, ready_port: int | None, timeout: float) -> str:
    import dns.message
    import dns.query
    import dns.rdatatype

    from openflame.dns.settings import load_settings

    if ready_port:
        with urllib.request.urlopen(f"http://{host}:{ready_port}/ready", timeout=timeout) as r:
            if r.status != 200:
                raise RuntimeError(f"CoreDNS /ready answered {r.status}")
    apex = load_settings().apex
    answer = dns.query.udp(dns.message.make_query(apex + ".", dns.rdatatype.SOA), host, port=port, timeout=timeout)
    if not any(rr.rdtype == dns.rdatatype.SOA for rr in answer.answer):
        raise RuntimeError(f"no SOA for {apex} from {host}:{port} (rcode {answer.rcode()})")
    return f"CoreDNS ok, SOA of {apex}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("service", choices=["registry", "node", "dns"])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=1053, help="dns: the DNS port CoreDNS listens on")
    p.add_argument("--ready-port", type=int, default=None, help="dns: CoreDNS's ready plugin port")
    p.add_argument("--timeout", type=float, default=3.0)
    a = p.parse_args(argv)
    try:
        if a.service == "registry":
            msg = check_registry(a.host, a.timeout)
        elif a.service == "node":
            msg = check_node(a.host, a.timeout)
        else:
            msg = check_dns(a.host, a.port, a.ready_port, a.timeout)
    except Exception as e:  # any failure is "unhealthy"; say which
        print(f"unhealthy: {a.service}: {e}", file=sys.stderr)
        return 1
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
