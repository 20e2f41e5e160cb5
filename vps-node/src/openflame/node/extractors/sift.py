"""SIFT through pycolmap (COLMAP's CPU SIFT): the default, needs no model files.

pycolmap's SIFT holds the GIL while it extracts (measured: two threads extract no faster than
one), so on a server two concurrent SIFT requests would take turns. With ``processes`` > 0 the
extraction runs in a small pool of worker processes (shared by every extractor with the same
options in this process); the workers hold only pycolmap's SIFT, not the map or the models, and
the request's thread waits without the GIL. Map building keeps ``processes`` 0 (in-thread).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, ClassVar

import numpy as np
import pycolmap

from . import Features, l2_normalise

#: (pid that made it, pool) per option set; a forked child never uses its parent's pool
_POOLS: dict[str, tuple[int, ProcessPoolExecutor]] = {}
_POOLS_LOCK = threading.Lock()
#: inside a worker process: one pycolmap.Sift per option set
_WORKER_SIFT: dict[str, pycolmap.Sift] = {}


def shutdown_pools() -> None:
    """Stop this process's SIFT worker pools (the node server's shutdown): their workers exit and
    their queues' semaphores are released, so nothing is left for the resource tracker to report."""
    with _POOLS_LOCK:
        mine = [key for key, (pid, _) in _POOLS.items() if pid == os.getpid()]
        pools = [_POOLS.pop(key)[1] for key in mine]
    for pool in pools:
        pool.shutdown(wait=True, cancel_futures=True)


def _make_sift(conf: dict[str, Any]) -> pycolmap.Sift:
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = int(conf["num_threads"])
    opts.max_image_size = 100_000  # the caller resizes; never let COLMAP resize silently
    opts.sift.max_num_features = int(conf["max_num_features"])
    opts.sift.peak_threshold = float(conf["peak_threshold"])
    opts.sift.first_octave = int(conf["first_octave"])
    return pycolmap.Sift(opts, device=pycolmap.Device.cpu)


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: exit when the parent is gone. A server killed by a signal (uvicorn
    re-raises SIGTERM after its shutdown) runs no exit handlers, so the pool never stops its workers."""

    from ..reconstruction import quiet_colmap

    quiet_colmap()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="sift-worker-parent-watch", daemon=True).start()


def _worker_extract(key: str, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs in a worker process: (keypoints [n, 4], descriptors [n, 128]) of ``gray``."""
    sift = _WORKER_SIFT.get(key)
    if sift is None:
        sift = _WORKER_SIFT[key] = _make_sift(json.loads(key))
    kps, desc = sift.extract(gray)
    return np.asarray(kps, dtype=np.float32), np.asarray(desc)


class SiftExtractor:
    name = "sift"
    default_conf: ClassVar[dict[str, Any]] = {
        "max_num_features": 4096,
        "peak_threshold": 0.0066667,
        "num_threads": 1,
        # COLMAP's default -1 first doubles the image: 4x the pixels for the finest octave.
        "first_octave": -1,
        # images whose long side is below this keep COLMAP's -1 whatever first_octave says (0: none)
        "upsample_below": 0,
        # worker processes for extraction (0: in the calling thread; "auto": one per core, at most 4)
        "processes": 0,
    }
    match_conf: ClassVar[dict[str, Any]] = {"ratio": 0.8, "min_similarity": 0.0}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        # pycolmap.Sift keeps scratch buffers: one instance per thread, so requests share no lock.
        self._local = threading.local()

    def _conf_for(self, gray: np.ndarray) -> dict[str, Any]:
        if max(gray.shape[:2]) < int(self.conf["upsample_below"]):
            return {**self.conf, "first_octave": -1}
        return self.conf

    def _sift(self, conf: dict[str, Any]) -> pycolmap.Sift:
        cache = getattr(self._local, "sift", None)
        if cache is None:
            cache = self._local.sift = {}
        fo = int(conf["first_octave"])
        if fo not in cache:
            cache[fo] = _make_sift(conf)
        return cache[fo]

    def _pool_key(self) -> str:
        """Extractors with the same options share a pool (the workers keep one pycolmap.Sift per option set)."""
        return json.dumps(self.conf, sort_keys=True)

    def _workers(self) -> int:
        """``processes``: a count, or "auto" (one per core, at most 4)."""
        p = self.conf["processes"]
        return min(4, os.cpu_count() or 1) if p == "auto" else int(p)

    def _pool(self) -> ProcessPoolExecutor | None:
        if self._workers() <= 0:
            return None
        key = self._pool_key()
        with _POOLS_LOCK:
            pid, pool = _POOLS.get(key, (None, None))
            if pid is None:
                # spawn, not fork: the server process runs threads (ORT, uvicorn) that fork would not copy sanely
                n = self._workers()
                pool = ProcessPoolExecutor(
                    max_workers=n,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_exit_with_parent,
                    initargs=(os.getpid(),),
                )
                _POOLS[key] = (os.getpid(), pool)
            elif pid != os.getpid():
                return None  # a forked worker process: it is the parallelism already, extract in-thread
            return pool

    def extract(self, gray: np.ndarray) -> Features:
        gray = np.ascontiguousarray(gray, dtype=np.uint8)
        conf = self._conf_for(gray)
        pool = self._pool()
        if pool is None:
            kps, desc = self._sift(conf).extract(gray)
        else:
            key = json.dumps(
                {k: v for k, v in conf.items() if k not in ("processes", "upsample_below")}, sort_keys=True
            )
            try:
                kps, desc = pool.submit(_worker_extract, key, gray).result()
            except BrokenProcessPool:  # a worker died: forget the pool (the next request starts one), extract here
                with _POOLS_LOCK:
                    _POOLS.pop(self._pool_key(), None)
                kps, desc = self._sift(conf).extract(gray)
        # pycolmap returns (x, y, scale, orientation) in COLMAP's pixel convention already.
        kps = np.asarray(kps, dtype=np.float32)
        return Features(kps[:, :2].copy(), l2_normalise(desc), kps[:, 2].astype(np.float32))
