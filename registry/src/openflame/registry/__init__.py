"""OpenFLAME registry: the control plane (organizations, domain proofs, node keys, services
with leases, signed manifests, publication to DNS, HTTP discovery). Guide: docs/registry.md.

Wire formats come from openflame.protocol.
"""
