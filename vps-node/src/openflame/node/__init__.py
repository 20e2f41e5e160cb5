"""OpenFLAME VPS node: map building (SfM, posed captures, COLMAP import) and the localization server.

Wire formats come from openflame.protocol. See docs/node-guide.md.
"""
