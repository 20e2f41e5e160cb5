"""OpenFLAME VPS node: map building and localization. Not built yet (issue 5).

Wire formats come from openflame.protocol.
"""
