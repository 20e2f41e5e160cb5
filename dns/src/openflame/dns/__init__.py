"""OpenFLAME DNS: geohash zones served by CoreDNS. Not built yet (issue 4).

Wire formats come from openflame.protocol.
"""
