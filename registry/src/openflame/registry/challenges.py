"""Domain-ownership challenges (ACME style): a DNS TXT record or an HTTPS well-known file.

- ``dns-01``: ``_openflame-challenge.<domain>  TXT  "<token>"``, looked up with dnspython
  against the configured resolvers (or the system's). It proves control of the domain's DNS,
  so it covers the domain and every name under it.
- ``http-01``: ``GET https://<domain>/.well-known/openflame-challenge/<token>`` answers the
  token as its body. It proves only that host (as in ACME, a web server on one name says
  nothing about the names under it). The fetch goes through :mod:`.safefetch`: public
  addresses only (unless the operator mapped the domain in ``challenge_http_overrides``), no
  redirects, a 4 KiB body cap and one 5 s deadline.

Both checks are coroutines bounded by a deadline, so a slow or hostile domain holds no thread.
A failure is a :class:`ChallengeFailed` with a generic message; what exactly went wrong is in
the registry's log (``openflame.registry.fetch``), not in the answer.
"""

from __future__ import annotations

import logging

import dns.exception
import dns.resolver

from .safefetch import FetchFailed, fetch, resolver

DNS_LABEL = "_openflame-challenge"
HTTP_PATH = "/.well-known/openflame-challenge/"
TIMEOUT_S = 5.0
log = logging.getLogger("openflame.registry.fetch")


class ChallengeFailed(Exception):
    pass


def dns_record_name(domain: str) -> str:
    return f"{DNS_LABEL}.{domain}"


async def check_dns(domain: str, token: str, resolvers: list[str]) -> None:
    name = dns_record_name(domain)
    try:
        answer = await resolver(resolvers, TIMEOUT_S).resolve(name, "TXT")
    except dns.resolver.NXDOMAIN as e:
        raise ChallengeFailed(f"{name} does not exist") from e
    except dns.resolver.NoAnswer as e:
        raise ChallengeFailed(f"{name} has no TXT record") from e
    except dns.exception.DNSException as e:
        log.info("dns-01 %s: %s", name, e)
        raise ChallengeFailed(f"DNS lookup of {name} failed (no answer within {TIMEOUT_S:g} s)") from e
    values = {b"".join(r.strings).decode(errors="replace") for r in answer}
    if token not in values:
        raise ChallengeFailed(f"{name} TXT does not hold the challenge token (found {len(values)} other values)")


def http_url(domain: str, token: str, overrides: dict[str, str]) -> str:
    base = overrides.get(domain, f"https://{domain}").rstrip("/")
    return f"{base}{HTTP_PATH}{token}"


async def check_http(domain: str, token: str, overrides: dict[str, str], resolvers: list[str] | None = None) -> None:
    url = http_url(domain, token, overrides)
    generic = f"the challenge token was not found at {http_url(domain, token, {})}"
    try:
        got = await fetch(url, timeout_s=TIMEOUT_S, allow_private=domain in overrides, resolvers=resolvers)
    except FetchFailed as e:
        log.info("http-01 %s: %s (%s)", domain, e.reason, e.detail)
        raise ChallengeFailed(generic) from None
    if got.status != 200 or got.body.strip().decode(errors="replace") != token:
        log.info("http-01 %s: HTTP %d from %s, %d body bytes", domain, got.status, got.address, len(got.body))
        raise ChallengeFailed(generic)
