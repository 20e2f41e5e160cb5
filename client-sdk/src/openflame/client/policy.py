"""The app's policy: which services a frame may go to, and how many per cycle.

- ``allowed_tlds`` / ``denied_tlds`` and ``allowed_domains`` / ``denied_domains`` match the
  organization's *verified* domain and the endpoint host (a domain rule matches the name and
  every name under it). Denials win.
- ``https_only``: drop services whose endpoint is plain ``http://`` (default on), except on
  loopback (``localhost``, 127.0.0.0/8, ``::1``), where a local test federation runs.
- ``max_services_per_cycle``: the privacy budget, the most services one image is sent to.
- ``subset``: which services fill the budget when there are more: ``trusted`` (best trust score
  first, then unscored ones), ``nearest`` (smallest coverage distance first) or ``random``.
- ``quarantined``: service ids the app never wants to contact.
"""

from __future__ import annotations

import ipaddress
import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal


def _norm(d: str) -> str:
    return d.strip().strip(".").lower()


def _loopback(host: str) -> bool:
    h = _norm(host).strip("[]")
    if h == "localhost" or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _under(name: str, domain: str) -> bool:
    name, domain = _norm(name), _norm(domain)
    return name == domain or name.endswith("." + domain)


@dataclass
class Policy:
    allowed_tlds: set[str] | None = None  # None: any
    denied_tlds: set[str] = field(default_factory=set)
    allowed_domains: set[str] | None = None
    denied_domains: set[str] = field(default_factory=set)
    https_only: bool = True
    max_services_per_cycle: int = 3
    subset: Literal["trusted", "nearest", "random"] = "trusted"
    quarantined: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.max_services_per_cycle < 1:
            raise ValueError("max_services_per_cycle must be >= 1")
        if self.subset not in ("trusted", "nearest", "random"):
            raise ValueError(f"subset must be trusted, nearest or random, got {self.subset!r}")
        self.allowed_tlds = None if self.allowed_tlds is None else {_norm(t) for t in self.allowed_tlds}
        self.denied_tlds = {_norm(t) for t in self.denied_tlds}

    def check(
        self, service_id: str, domain: str, host: str, scheme: str = "https", on_loopback: bool = False
    ) -> str | None:
        """None when the service may be used, else the reason it may not. ``on_loopback``: the
        endpoint is reached on a loopback address by a development override (client.resolve)."""
        if service_id in self.quarantined:
            return "policy: quarantined"
        if self.https_only and scheme != "https" and not (on_loopback or _loopback(host)):
            return "policy: plain-http endpoint (set https_only=False to allow)"
        for name in dict.fromkeys((_norm(domain), _norm(host))):  # domain first: a stable message
            tld = name.rsplit(".", 1)[-1]
            if tld in self.denied_tlds:
                return f"policy: TLD .{tld} is denied"
            if self.allowed_tlds is not None and tld not in self.allowed_tlds:
                return f"policy: TLD .{tld} is not allowed"
            if any(_under(name, d) for d in self.denied_domains):
                return f"policy: domain {name} is denied"
            if self.allowed_domains is not None and not any(_under(name, d) for d in self.allowed_domains):
                return f"policy: domain {name} is not allowed"
        return None

    def choose(
        self,
        candidates: Iterable[str],
        *,
        trust: Mapping[str, float] | None = None,
        distance_m: Mapping[str, float] | None = None,
        rng: random.Random | None = None,
        level_rank: Mapping[str, int] | None = None,
    ) -> list[str]:
        """At most ``max_services_per_cycle`` of the candidates, by the ``subset`` rule; with
        ``level_rank`` (0: on the device's floor, 1: may be), same floor first, then that rule."""
        c = sorted({s for s in candidates if s not in self.quarantined})
        if self.subset == "random":
            (rng or random.Random()).shuffle(c)
        elif self.subset == "nearest":
            d = distance_m or {}
            c.sort(key=lambda s: d.get(s, float("inf")))
        else:
            t = trust or {}
            c.sort(key=lambda s: (s not in t, t.get(s, 0.0)))
        if level_rank:
            c.sort(key=lambda s: level_rank.get(s, 1))  # stable: the subset rule's order within a rank
        return c[: self.max_services_per_cycle]
