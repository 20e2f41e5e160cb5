"""The client of protocol version 1, frozen: what deployed apps run while registries move to version 2.

``dnssd.py`` and ``discovery.py`` are verbatim copies of ``client-sdk/src/openflame/protocol/dnssd.py``
and ``client-sdk/src/openflame/client/discovery.py`` at commit f077225 (the last version-1 release),
with only their imports pointed here (the modules they import are unchanged since);
``tests/dns/test_versions.py`` runs them against the zones of this version.
"""
