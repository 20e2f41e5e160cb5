"""OpenFLAME DNS: geohash zones rendered from the registry's published set, served by CoreDNS.

Wire formats (names, DNS-SD records) come from openflame.protocol; this package decides the
zone layout, writes the files and runs CoreDNS.
"""
