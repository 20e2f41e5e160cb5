"""The OpenFLAME client SDK: discovery, policy, fan-out, selector, stitcher, session, trajectories.

See docs/app-guide.md. Modules: :mod:`trajectory` (TUM/EuRoC, ATE), :mod:`geometry` (Umeyama,
rotation averaging), :mod:`selector`, :mod:`stitcher`, :mod:`discovery`, :mod:`policy`,
:mod:`fanout`, :mod:`session`, :mod:`simulator`, :mod:`evaluation`.
"""
