"""The local federation demo (``openflame demo``): a generated building, three organizations'
VPS nodes, a registry, CoreDNS and a walking client, all on this machine."""
