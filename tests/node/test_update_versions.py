"""Map versions (openflame.node.versions): the pointer is read strictly, replaced atomically, and
a new version the holder cannot load leaves the served one in service; an update whose photos see
nothing of the map writes nothing."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from openflame.node import versions
from openflame.node.bundle import MapBundle
from openflame.node.maps import MapHolder
from openflame.node.update import update_map
from openflame.testbed import living


def _fake_bundle(path: Path, version: int = 1) -> Path:
    path.mkdir(parents=True)
    (path / "metadata.json").write_text(json.dumps({"version": version}))
    return path


def test_pointer_is_strict_and_set_current_is_a_rollback(tmp_path: Path):
    root = _fake_bundle(tmp_path / "map")
    assert versions.resolve(root).version == 1 and versions.next_version(root) == 2
    _fake_bundle(versions.version_dir(root, 2), 2)
    assert versions.set_current(root, 2).path == root / "versions" / "2"
    assert versions.known_versions(root) == [1, 2] and versions.next_version(root) == 3
    assert versions.set_current(root, 1).path == root  # a rollback
    with pytest.raises(ValueError, match="no version 7"):
        versions.set_current(root, 7)
    for bad in ('{"format": "openflame-map-versions/1", "version": 2, "path": "versions/../../etc"}',
                '{"format": "openflame-map-versions/1", "version": 3, "path": "versions/3"}',
                '{"format": "other", "version": 2, "path": "versions/2"}', "not json", "x" * 5000):  # fmt: skip
        (root / versions.POINTER).write_text(bad)
        with pytest.raises(ValueError):
            versions.resolve(root)


def test_a_version_that_does_not_load_leaves_the_served_one(tmp_path: Path):
    root = _fake_bundle(tmp_path / "map")
    loads: list[Path] = []

    class Loc:
        def __init__(self, version: int) -> None:
            self.bundle = type("B", (), {"version": version})()

    def load(r: Path):
        loads.append(r)
        res = versions.resolve(r)
        if res.version == 2:
            raise OSError("truncated file")
        return Loc(res.version)

    holder = MapHolder(root, None, Loc(1), load=load)
    swapped: list[int] = []
    holder.on_swap(lambda loc: swapped.append(loc.bundle.version))
    assert not holder.check() and not loads  # nothing new
    _fake_bundle(versions.version_dir(root, 2), 2)
    versions.set_current(root, 2)
    assert not holder.check() and holder.version == 1 and "did not load" in holder.last_error
    _fake_bundle(versions.version_dir(root, 3), 3)
    versions.set_current(root, 3)
    assert holder.check() and holder.version == 3 and swapped == [3] and holder.last_error is None
    loc, v = holder.current()
    assert loc.bundle.version == v == 3


def test_an_update_whose_photos_see_nothing_of_the_map_writes_nothing(tmp_path: Path):
    from openflame.testbed import building as bld

    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    b = living.building()
    museum = next(r for r in b.rooms if r.name == "museum")
    views = [(f"museum{i}.png", b.render(bld.camera_pose(np.array([museum.x0 + 2 + i, museum.y0 + 2, 1.5]),
                                                          math.pi / 2 + 0.3 * i)), None) for i in range(3)]  # fmt: skip
    photos = living.write_images(tmp_path / "photos", views)
    with pytest.raises(RuntimeError, match="nothing was written"):
        update_map(lab, photos, camera=living.CAMERA, work_dir=tmp_path / "work")
    assert versions.known_versions(lab) == [1] and not (lab / versions.POINTER).exists()
    assert MapBundle(lab).meta.version == 1
    shutil.rmtree(tmp_path / "work")
    # A photo named like a map image is refused before any work.
    shutil.copy(photos / "museum0.png", photos / "lab-scan00.png")
    with pytest.raises(ValueError, match="rename them"):
        update_map(lab, photos, camera=living.CAMERA)
