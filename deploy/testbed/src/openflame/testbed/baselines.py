"""Settings of before that the benchmarks run beside today's defaults, side by side in one run.

``NODE_HOT_PATH_BEFORE``: the node's hot-path settings before the hot-path work
(docs/node-guide.md "Hot path", docs/decisions.md): every query keypoint, the configurations'
query options, no point matching, no weak-query retry, the libraries' default thread counts.
``bench/node_bench.py`` runs them as its ``baseline``; a node never ships them.
"""

from __future__ import annotations

from typing import Any

NODE_HOT_PATH_BEFORE: dict[str, Any] = {
    "query_max_keypoints": None,
    "query_options": {},
    "point_matching": [],
    "query_retry": False,
    "library_threads": 0,
}
