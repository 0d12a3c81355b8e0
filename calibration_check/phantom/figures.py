"""Figures of a calibration-check phantom (docs/calibration_check.md, "The phantom").

:func:`phantom_figures` draws, from a phantom folder (``check/`` and ``truth/``):

* ``check_phantom_photos.png``: six of the photos, the truth's bead centres and board
  corners projected on them (rings and dots);
* ``check_phantom_endoscope.png``: the endoscope's raw pair with the truth's corners
  projected through the raw rig (lens distortion included);
* ``check_phantom_ct.png``: the CT seen from above and from the side (maximum intensity
  projections along the grid's j and k axes, -1000 to 2500 HU), the truth's bead
  centres ringed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import SimpleITK as sitk

from servct_reg import frames
from servct_reg.pngio import write_bgr8

from .truth import load_check_truth


def _label(img, text):
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def _project(K, cam_from_x, points, dist=None):
    rvec, _ = cv2.Rodrigues(np.asarray(cam_from_x)[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points, float), rvec, np.asarray(cam_from_x)[:3, 3], np.asarray(K, float),
                              None if dist is None else np.asarray(dist, float))
    return uv.reshape(-1, 2)


def _photos_sheet(root, truth, width=320):
    obj = truth.object
    picks = np.linspace(0, len(truth.photos) - 1, min(6, len(truth.photos))).round().astype(int)
    tiles = []
    for k in picks:
        photo = truth.photos[k]
        img = cv2.imread(str(root / "check" / "photos" / photo.file))
        for u, v in _project(photo.K, photo.cam_from_board, obj.corner_points()):
            cv2.circle(img, (int(round(u)), int(round(v))), 2, (0, 0, 255), -1, cv2.LINE_AA)
        depth = frames.apply(photo.cam_from_board, obj.bead_centres())[:, 2]
        for (u, v), z, b in zip(_project(photo.K, photo.cam_from_board, obj.bead_centres()), depth, obj.beads):
            r = photo.K[0, 0] * 0.5 * b.diameter_mm / z
            cv2.circle(img, (int(round(u)), int(round(v))), int(round(1.6 * r)), (255, 255, 255), 1, cv2.LINE_AA)
        scale = width / img.shape[1]
        tiles.append(_label(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), photo.file))
    per_row = 3 if len(tiles) >= 3 else len(tiles)
    rows = [np.hstack(tiles[i:i + per_row]) for i in range(0, len(tiles) - len(tiles) % per_row, per_row)]
    return np.vstack(rows)


def _endoscope_pair(root, truth, scale=0.6):
    rig, e = truth.doc["rig"], truth.endoscope
    out = []
    for side, K, D, cam_from_ct in (("left", rig["K1"], rig["D1"], e.left_raw_from_ct),
                                    ("right", rig["K2"], rig["D2"], e.right_raw_from_ct)):
        img = cv2.imread(str(root / "check" / "endoscope" / f"{side}.png"))
        for u, v in _project(K, cam_from_ct, truth.corners_ct, D):
            cv2.circle(img, (int(round(u)), int(round(v))), 3, (0, 0, 255), -1, cv2.LINE_AA)
        out.append(_label(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), f"raw {side}"))
    return np.hstack(out)


def _ct_views(root, truth, scale=2.0):
    image = sitk.ReadImage(str(root / "check" / "ct.nii.gz"))
    hu = sitk.GetArrayFromImage(image).astype(np.float32)  # (k, j, i)
    spacing = np.array(image.GetSpacing())
    idx = np.array([image.TransformPhysicalPointToContinuousIndex(tuple(map(float, c)))
                    for c in truth.bead_centres_ct])

    def window(a):
        return cv2.cvtColor((np.clip((a + 1000.0) / 3500.0, 0, 1) * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)

    views = []
    for axis, name, (col, row), (sc, sr) in ((1, "CT from above (MIP along j)", (0, 2), (spacing[0], spacing[2])),
                                             (0, "CT from the side (MIP along k)", (0, 1), (spacing[0], spacing[1]))):
        mip = window(hu.max(axis=axis))
        fx, fy = scale * sc / min(sc, sr), scale * sr / min(sc, sr)
        img = cv2.resize(mip, None, fx=fx, fy=fy, interpolation=cv2.INTER_NEAREST)
        for p in idx:
            cv2.circle(img, (int(round(p[col] * fx)), int(round(p[row] * fy))), int(round(4 * fx)), (0, 200, 255), 1,
                       cv2.LINE_AA)
        views.append(_label(img, name))
    height = max(v.shape[0] for v in views)
    return np.hstack([cv2.copyMakeBorder(v, 0, height - v.shape[0], 0, 4, cv2.BORDER_CONSTANT) for v in views])


def phantom_figures(root, out_dir) -> list:
    """Write the phantom's figures (see the module notes).

    Parameters
    ----------
    root : str or Path
        A phantom folder from :func:`calibration_check.phantom.generate_check_phantom`.
    out_dir : str or Path

    Returns
    -------
    list of Path
        The PNG files written.
    """
    root, out_dir = Path(root), Path(out_dir)
    truth = load_check_truth(root / "truth")
    out = []
    for name, img in (("check_phantom_photos.png", _photos_sheet(root, truth)),
                      ("check_phantom_endoscope.png", _endoscope_pair(root, truth)),
                      ("check_phantom_ct.png", _ct_views(root, truth))):
        write_bgr8(out_dir / name, img)
        out.append(out_dir / name)
    return out
