"""Map update against a rebuild, side by side in one run (docs/node-guide.md "Maps that live").

The generated building's lab (openflame.testbed.living: an 18-view posed scan, cached), changed (a
new wall texture, a new panel), and 14 photos of the change. Timed, each ``--repeats`` times,
alternating which goes first:

- ``update``: ``openflame.node.update.update_map`` (the 14 photos registered into the map, its
  cameras fixed; a new version written and put in service);
- ``rebuild``: ``openflame.node.build.build`` from all 32 photos (incremental SfM, as an
  organization without update must do; the same known intrinsics; a new, unrelated frame);
- ``rebuild_posed``: triangulation of all 32 photos with their true poses (a lower bound no
  organization has: it needs the new photos' poses, which is what update finds).

Prints one JSON object and a final ``summary: ...`` line with the ratios.
Usage: .venv/bin/python bench/update_bench.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1, help="runs of each (at least 1)")
    a = ap.parse_args()
    if a.repeats < 1:
        ap.error("--repeats must be at least 1")

    import numpy as np
    import pycolmap

    from openflame.node.build import build, build_from_kapture
    from openflame.node.update import update_map
    from openflame.testbed import building as bld
    from openflame.testbed import living

    base = living.base_map()
    photos_views = living.cached_views("update")
    root = Path(tempfile.mkdtemp(prefix="openflame-update-bench-"))
    try:
        photos = living.write_images(root / "photos", photos_views)
        # Every photo the organization has after the change: the scan's and the new ones.
        b = living.building()
        scan = living.scan(b, living.lab(b), living.SCAN_VIEWS, [living.DEMO_SEED, 27])
        every = scan + photos_views
        allimg = living.write_images(root / "all", every)
        bld.write_kapture(root / "kapture", every)
        cams = {
            n: pycolmap.Camera(model=living.CAMERA[0], width=bld.W, height=bld.H, params=living.CAMERA[1])
            for n, _, _ in every
        }
        runs: dict[str, list[float]] = {"update": [], "rebuild": [], "rebuild_posed": []}
        info: dict[str, dict] = {}

        def run(kind: str, i: int) -> None:
            work = root / f"{kind}-{i}"
            t0 = time.perf_counter()
            if kind == "update":
                m = living.copy_map(base, work / "map")
                t0 = time.perf_counter()  # the copy is not part of an update
                r = update_map(m, photos, camera=living.CAMERA, work_dir=work / "work")
                info[kind] = {"registered": r.registered, "of": r.new_images, "points": r.points_after,
                              "max_camera_shift": r.max_camera_shift, "stages_s": r.stages_s}  # fmt: skip
            elif kind == "rebuild":
                out = build(work / "map", allimg, "sift", cameras=cams, work_dir=work / "work")
                meta = json.loads((out / "metadata.json").read_text())
                info[kind] = {"registered": meta["num_images"], "of": len(every), "points": meta["num_points3D"]}
            else:
                out = build_from_kapture(work / "map", root / "kapture", "sift", work_dir=work / "work")
                meta = json.loads((out / "metadata.json").read_text())
                info[kind] = {"registered": meta["num_images"], "of": len(every), "points": meta["num_points3D"]}
            runs[kind].append(time.perf_counter() - t0)
            shutil.rmtree(work, ignore_errors=True)

        kinds = list(runs)
        for i in range(a.repeats):
            for kind in kinds if i % 2 == 0 else kinds[::-1]:
                run(kind, i)
        med = {k: float(np.median(v)) for k, v in runs.items()}
        out = {
            "map": {"scan_views": living.SCAN_VIEWS, "new_photos": len(photos_views), "conf": "sift"},
            "seconds": runs,
            "median_s": med,
            "rebuild_over_update": med["rebuild"] / med["update"],
            "rebuild_posed_over_update": med["rebuild_posed"] / med["update"],
            "results": info,
            "repeats": a.repeats,
        }
        print(json.dumps(out, indent=2))
        print(
            f"summary: update {med['update']:.1f} s, rebuild (SfM) {med['rebuild']:.1f} s "
            f"({out['rebuild_over_update']:.2f}x the update), posed rebuild {med['rebuild_posed']:.1f} s "
            f"({out['rebuild_posed_over_update']:.2f}x); median of {a.repeats}"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
