"""The hot-path settings (docs/node-guide.md "Hot path"): query keypoint cap, per-extractor query options, point
matching, library threads. Speed is measured in bench/node_bench.py, not here; these tests check
that each setting does what it says."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from openflame.node.config import CONFS, NodeSettings, get_conf, load_settings
from openflame.node.extract_features import QueryFeaturizer
from openflame.node.images import read_image
from openflame.node.localizer import mean_point_descriptors
from openflame.node.threads import use_library_threads
from openflame.testbed.baselines import NODE_HOT_PATH_BEFORE

from .conftest import SACRE, need


def _blas_threads() -> int:
    return max(lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas")


def test_library_threads_one_then_back_to_the_default() -> None:
    use_library_threads(0)  # an earlier Localizer in this process may have set 1
    default_blas, default_cv = _blas_threads(), cv2.getNumThreads()
    assert default_blas >= 1 and default_cv >= 1
    try:
        use_library_threads(1)
        assert _blas_threads() == 1
        assert cv2.getNumThreads() == 1
        use_library_threads(0)
        assert _blas_threads() == default_blas
        assert cv2.getNumThreads() == default_cv
    finally:
        use_library_threads(0)


def test_baseline_hot_path_is_a_valid_settings_override() -> None:
    base = NodeSettings(**NODE_HOT_PATH_BEFORE)
    assert base.query_max_keypoints is None and base.query_options == {} and base.point_matching == []
    new = NodeSettings()
    assert new.query_max_keypoints == 2048 and new.library_threads == 1
    assert new.point_matching == ["xfeat"] and new.query_options["sift"]["first_octave"] == 0
    assert new.query_options["sift"]["processes"] == "auto"  # one worker per core, at most 4
    from openflame.node.extractors.sift import SiftExtractor

    assert 1 <= SiftExtractor(new.query_options["sift"])._workers() <= 4


def test_hot_path_settings_from_a_file(tmp_path) -> None:
    path = tmp_path / "node.toml"
    path.write_text(
        "[node]\nquery_max_keypoints = 1024\npoint_matching = []\n[node.query_options.sift]\nfirst_octave = -1\n"
    )
    s = load_settings(path)
    assert (
        s.query_max_keypoints == 1024 and s.point_matching == [] and s.query_options == {"sift": {"first_octave": -1}}
    )
    with pytest.raises(ValueError, match="query_max_keypoints"):
        load_settings(None, {"query_max_keypoints": 3})


def test_query_keypoint_cap_and_options_reach_the_extractor() -> None:
    conf = get_conf("sift")
    default = QueryFeaturizer(conf, query=True)
    capped = QueryFeaturizer(conf, query=True, max_keypoints=1000, options={"sift": {"first_octave": 0}})
    assert default.extractor.conf["max_num_features"] == 4096 and default.extractor.conf["first_octave"] == -1
    assert capped.extractor.conf["max_num_features"] == 1000 and capped.extractor.conf["first_octave"] == 0
    # The cap never raises the configuration's own limit; options of other extractors are ignored.
    low = QueryFeaturizer(conf, query=True, max_keypoints=10_000, options={"xfeat": {"top_k": 5}})
    assert low.extractor.conf["max_num_features"] == 4096
    # Map building is untouched by the server's query settings.
    assert CONFS["sift"]["features"]["conf"] == {"max_num_features": 4096}


def test_sift_first_octave_zero_extracts_fewer_finer_scale_features() -> None:
    rgb = read_image(sorted(need(SACRE / "mapping").iterdir())[0])
    rgb = cv2.resize(rgb, (640, round(rgb.shape[0] * 640 / rgb.shape[1])), interpolation=cv2.INTER_AREA)
    conf = get_conf("sift")
    full = QueryFeaturizer(conf, query=True).local(rgb)
    fast = QueryFeaturizer(conf, query=True, options={"sift": {"first_octave": 0}}).local(rgb)
    assert 200 < len(fast.keypoints) < len(full.keypoints)
    # The doubled first octave is what finds the finest keypoints (scale ~1-2 px): first_octave 0 has none of them.
    assert np.percentile(full.scores, 5) < np.percentile(fast.scores, 5)


def test_mean_point_descriptors_average_every_observation() -> None:
    rng = np.random.default_rng(0)

    def unit(n: int) -> np.ndarray:
        x = rng.normal(size=(n, 8))
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    # Point 0 seen in both images, point 1 only in the first, point 2 only in the second.
    d_a, d_b = unit(2), unit(2)
    bundle = SimpleNamespace(
        xyz=np.zeros((3, 3)),
        images=[SimpleNamespace(descriptors=d_a), SimpleNamespace(descriptors=d_b)],
    )
    rows = [np.array([0, 1]), np.array([2, 0])]
    P = mean_point_descriptors(bundle, rows)
    mean0 = d_a[0].astype(np.float64) + d_b[1]
    assert np.allclose(P[0], mean0 / np.linalg.norm(mean0), atol=1e-6)
    assert np.allclose(P[1], d_a[1], atol=1e-6) and np.allclose(P[2], d_b[0], atol=1e-6)
    assert np.allclose(np.linalg.norm(P, axis=1), 1.0, atol=1e-6)


def test_sift_in_worker_processes_gives_the_same_features() -> None:
    from openflame.node.extractors.sift import SiftExtractor

    gray = cv2.cvtColor(read_image(sorted(need(SACRE / "mapping").iterdir())[1]), cv2.COLOR_RGB2GRAY)
    gray = cv2.resize(gray, (640, round(gray.shape[0] * 640 / gray.shape[1])), interpolation=cv2.INTER_AREA)
    here = SiftExtractor({"first_octave": 0}).extract(gray)
    pooled = SiftExtractor({"first_octave": 0, "processes": 1}).extract(gray)
    assert len(here.keypoints) > 200
    assert np.array_equal(here.keypoints, pooled.keypoints) and np.array_equal(here.descriptors, pooled.descriptors)


def test_a_weak_fast_query_is_extracted_again_the_configuration_s_way() -> None:
    from openflame.node.localizer import Localizer

    conf = get_conf("sift")
    fast = QueryFeaturizer(conf, query=True, max_keypoints=2048, options={"sift": {"first_octave": 0, "processes": 1}})
    full = fast.variant(options={"sift": {"processes": 1}})
    assert full is not fast and full.retrieval is fast.retrieval
    assert full.extractor.conf["first_octave"] == -1 and full.extractor.conf["max_num_features"] == 4096
    assert full.extractor.conf["processes"] == 1
    assert fast.variant(max_keypoints=2048, options={"sift": {"first_octave": 0, "processes": 1}}) is fast
    # A Localizer keeps the configuration's extraction for its retries only where the fast one differs.
    bundle = SimpleNamespace(meta=SimpleNamespace(conf=conf), images=[], xyz=np.zeros((0, 3)), globals=None, path=None)
    bundle.rows = lambda ids: np.zeros(0, np.int64)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("openflame.node.localizer.load_calibration", lambda path: None)
        assert Localizer(bundle, NodeSettings()).retry_featurizer is not None
        assert Localizer(bundle, NodeSettings(**NODE_HOT_PATH_BEFORE)).retry_featurizer is None
        assert Localizer(bundle, NodeSettings(query_retry=False)).retry_featurizer is None


def test_small_images_keep_the_doubled_first_octave() -> None:
    from openflame.node.extractors.sift import SiftExtractor

    gray = cv2.cvtColor(read_image(sorted(need(SACRE / "mapping").iterdir())[2]), cv2.COLOR_RGB2GRAY)
    small = cv2.resize(gray, (640, round(gray.shape[0] * 640 / gray.shape[1])), interpolation=cv2.INTER_AREA)
    large = cv2.resize(gray, (900, round(gray.shape[0] * 900 / gray.shape[1])), interpolation=cv2.INTER_AREA)
    full, fast = SiftExtractor({}), SiftExtractor({"first_octave": 0, "upsample_below": 800})
    # Below 800 px the fast options extract exactly what COLMAP's defaults do; above, fewer features.
    assert np.array_equal(full.extract(small).keypoints, fast.extract(small).keypoints)
    assert len(fast.extract(large).keypoints) < len(full.extract(large).keypoints)


def test_sift_workers_exit_when_the_server_is_killed(tmp_path) -> None:
    """uvicorn re-raises SIGTERM after its shutdown, so no exit handler stops the pool: the workers
    watch their parent and exit on their own."""
    import os
    import subprocess
    import sys
    import time

    script = tmp_path / "server.py"
    script.write_text(
        "import os, signal, numpy as np\n"
        "from openflame.node.extractors.sift import SiftExtractor, _POOLS\n"
        "if __name__ == '__main__':\n"
        "    ex = SiftExtractor({'first_octave': 0, 'processes': 1})\n"
        "    ex.extract(np.random.default_rng(0).integers(0, 255, (240, 320)).astype(np.uint8))\n"
        "    print(*next(iter(_POOLS.values()))[1]._processes, flush=True)\n"
        "    signal.signal(signal.SIGTERM, signal.SIG_DFL)\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == -15
    workers = [int(p) for p in out.stdout.split()]
    assert workers

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 10
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in workers)
