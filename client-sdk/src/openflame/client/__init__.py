"""The OpenFLAME client SDK: discovery, policy, fan-out, selector, stitcher, session, trajectories.

See docs/app-guide.md. Modules: :mod:`config` (trusted registries, resolver), :mod:`discovery`
(DNS-SD, manifest fetch and verification), :mod:`policy`, :mod:`fanout`, :mod:`selector`,
:mod:`stitcher`, :mod:`session`, :mod:`timing` (time offsets), :mod:`trajectory` (TUM/EuRoC, ATE),
:mod:`landmarks` (waypoints placed in the app's frame), :mod:`cli` (``openflame discover``). The
development resolver override (curl's ``--resolve``) is :mod:`openflame.common.resolve`, shared
with the node's ``openflame node localize``. The geometry (Umeyama, rotation averages) is
:mod:`openflame.protocol.geometry`; the simulator and evaluation are in the testbed
(:mod:`openflame.testbed`).
"""
