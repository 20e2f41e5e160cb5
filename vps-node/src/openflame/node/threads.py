"""Threads that numpy's BLAS and OpenCV start inside one request, process-wide.

Both libraries default to one thread per core for every matrix product or image operation. On
the node that is the wrong default: each request's products and resizes are small, and two
requests in flight each spread over both cores and wait for each other's threads
(bench/node_bench.py: two clients gained 1.45x over one). With one thread each, a request runs
on one core and concurrent requests use the others. :func:`use_library_threads` is cheap when
nothing changes; the setting is process-wide (threadpoolctl for BLAS, ``cv2.setNumThreads``).
"""

from __future__ import annotations

import threading

_lock = threading.Lock()
_current: int | None = None  # what was last set (None: never touched)
_default: tuple[int, int] | None = None  # the libraries' own counts (BLAS, OpenCV), to restore "0"


def use_library_threads(n: int) -> None:
    """Run BLAS and OpenCV with ``n`` threads (0: the libraries' defaults, one per core)."""
    global _current, _default
    if n == _current or (n == 0 and _current is None):
        return
    with _lock:
        import cv2
        from threadpoolctl import ThreadpoolController

        blas = ThreadpoolController().select(user_api="blas")
        if _default is None:
            counts = [lib["num_threads"] for lib in blas.info()]
            _default = (max(counts) if counts else 1, cv2.getNumThreads())
        blas.limit(limits=n if n > 0 else _default[0])
        # OpenCV: setNumThreads(1) or (0) both mean "run in the calling thread".
        cv2.setNumThreads(n if n > 0 else _default[1])
        _current = n
