"""Optional refinement of a posed capture's map: bundle adjustment with the capture's camera
positions as priors (COLMAP's pose-prior bundle adjuster), for phone VIO that drifted over a long
scan. The reprojection error is reported before and after; the refined map is kept only when
it lowers the error by ``min_gain`` (else the capture's poses are kept as they were). The
intrinsics stay fixed (the app's calibration); the priors (``sigma_m`` per axis) keep the map
in the capture's metric, gravity-aligned world.
"""

from __future__ import annotations

import numpy as np
import pycolmap


def refine(
    rec: pycolmap.Reconstruction,
    centres: dict[str, np.ndarray],
    *,
    sigma_m: float = 0.05,
    min_gain: float = 0.05,
) -> tuple[pycolmap.Reconstruction, dict]:
    """(The map to keep, a report: errors before/after in pixels, kept, how far cameras moved)."""
    rec.update_point_3d_errors()
    before = float(rec.compute_mean_reprojection_error())
    out = pycolmap.Reconstruction(rec)
    cfg = pycolmap.BundleAdjustmentConfig()
    priors = []
    for img in out.images.values():
        if not img.has_pose:
            continue
        cfg.add_image(img.image_id)
        if img.name in centres:
            priors.append(
                pycolmap.PosePrior(
                    position=np.asarray(centres[img.name], float),
                    position_covariance=np.eye(3) * sigma_m**2,
                    coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
                    corr_data_id=img.data_id,
                )
            )
    for cid in out.cameras:
        cfg.set_constant_cam_intrinsics(cid)
    opts = pycolmap.BundleAdjustmentOptions()
    ba = pycolmap.create_pose_prior_bundle_adjuster(opts, pycolmap.PosePriorBundleAdjustmentOptions(), cfg, priors, out)
    ba.solve()
    out.update_point_3d_errors()  # the points' stored errors are not updated by the solve
    after = float(out.compute_mean_reprojection_error())
    moved = [
        float(np.linalg.norm(out.image(i).projection_center() - rec.image(i).projection_center()))
        for i in out.reg_image_ids()
    ]
    keep = after < before * (1 - min_gain)
    report = {
        "reprojection_error_before_px": round(before, 4),
        "reprojection_error_after_px": round(after, 4),
        "kept": "refined" if keep else "capture poses",
        "max_camera_move_m": round(max(moved, default=0.0), 4),
        "priors": len(priors),
    }
    return (out if keep else rec), report
