"""OpenFLAME wire formats: the one implementation every part uses.

Modules: :mod:`geocell` (geohash cells and DNS names), :mod:`coverage` (GeoJSON coverage),
:mod:`covering` (publication coverings and query cells), :mod:`dnssd` (DNS-SD records),
:mod:`canonical` (RFC 8785), :mod:`keys`, :mod:`manifest`, :mod:`signing`, :mod:`pose`,
:mod:`localization`. The normative text is ``docs/protocol.md``.
"""

#: The version of docs/protocol.md this package implements (its heading; tests/protocol checks it).
PROTOCOL_VERSION = "1.3"
