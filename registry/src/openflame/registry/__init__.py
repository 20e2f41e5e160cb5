"""OpenFLAME registry: the control plane. Not built yet (issue 3).

Wire formats come from openflame.protocol.
"""
