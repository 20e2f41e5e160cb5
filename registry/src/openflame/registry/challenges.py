"""Domain-ownership challenges (ACME style): a DNS TXT record or an HTTPS well-known file.

- ``dns-01``: ``_openflame-challenge.<domain>  TXT  "<token>"``, looked up with dnspython
  against the configured resolvers (or the system's);
- ``http-01``: ``GET https://<domain>/.well-known/openflame-challenge/<token>`` answers the
  token as its body (redirects are not followed).
"""

from __future__ import annotations

import dns.exception
import dns.nameserver
import dns.resolver
import httpx

DNS_LABEL = "_openflame-challenge"
HTTP_PATH = "/.well-known/openflame-challenge/"


class ChallengeFailed(Exception):
    pass


def dns_record_name(domain: str) -> str:
    return f"{DNS_LABEL}.{domain}"


def _resolver(resolvers: list[str]) -> dns.resolver.Resolver:
    if not resolvers:
        return dns.resolver.Resolver()
    r = dns.resolver.Resolver(configure=False)
    servers = []
    for spec in resolvers:
        host, _, port = spec.rpartition(":") if spec.count(":") == 1 else (spec, "", "")
        servers.append(dns.nameserver.Do53Nameserver(host or spec, int(port) if port else 53))
    r.nameservers = servers
    r.lifetime = 5.0
    return r


def check_dns(domain: str, token: str, resolvers: list[str]) -> None:
    name = dns_record_name(domain)
    try:
        answer = _resolver(resolvers).resolve(name, "TXT")
    except dns.resolver.NXDOMAIN as e:
        raise ChallengeFailed(f"{name} does not exist") from e
    except dns.resolver.NoAnswer as e:
        raise ChallengeFailed(f"{name} has no TXT record") from e
    except dns.exception.DNSException as e:
        raise ChallengeFailed(f"DNS lookup of {name} failed: {e}") from e
    values = {b"".join(r.strings).decode(errors="replace") for r in answer}
    if token not in values:
        raise ChallengeFailed(f"{name} TXT does not hold the challenge token (found {len(values)} other values)")


def http_url(domain: str, token: str, overrides: dict[str, str]) -> str:
    base = overrides.get(domain, f"https://{domain}").rstrip("/")
    return f"{base}{HTTP_PATH}{token}"


def check_http(domain: str, token: str, overrides: dict[str, str]) -> None:
    url = http_url(domain, token, overrides)
    try:
        resp = httpx.get(url, timeout=5.0, follow_redirects=False)
    except httpx.HTTPError as e:
        raise ChallengeFailed(f"GET {url} failed: {e}") from e
    if resp.status_code != 200:
        raise ChallengeFailed(f"GET {url} answered HTTP {resp.status_code}")
    if resp.content[:256].strip().decode(errors="replace") != token:
        raise ChallengeFailed(f"GET {url} did not answer the challenge token")
