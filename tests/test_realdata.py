"""Real captures from other labs (``../shared/data``); each test skips cleanly when absent.

Reference figures are those of ``../shared/data/README.md``, obtained by
running the authors' own code on the same files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.camera import PinholeModel
from fringescan.processing.geometry import projector_from_phase, triangulate
from fringescan.processing.phase import phase_from_equal_steps
from fringescan.processing.unwrap import (
    threshold_gray_code,
    unwrap_floodfill,
    unwrap_gray_code,
    unwrap_quality_guided,
    wrap,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
pytestmark = pytest.mark.realdata


def _need(folder: str) -> Path:
    path = DATA / folder
    if not path.is_dir():
        pytest.skip(f"{path} is not here (real data lives in ../shared/data)")
    return path


def _read(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img.astype(np.float64)


@pytest.fixture(scope="module")
def slmaster():
    """Decode the SLMaster 12-step + complementary Gray-code capture once for the module."""
    import cv2

    root = _need("slmaster_monocular")
    frames = np.stack([_read(root / "L" / f"{i}.png") for i in range(18)])
    phase = phase_from_equal_steps(frames[:12])
    valid = phase.modulation > 10  # the data README's threshold (gray levels)
    # SLMaster's Gray threshold is the per-pixel mean of the 12 phase frames.
    bits = threshold_gray_code(frames[12:], threshold=frames[:12].mean(axis=0))
    # The authors' fringes start at phase pi (their Phi = phi + 2 pi K + pi), so the
    # decoder's phi' in [0, 2 pi) is our wrapped phase shifted by pi.
    shifted = np.where(valid, wrap(phase.wrapped_phase + np.pi), np.nan)
    absolute = unwrap_gray_code(shifted, bits[:5], complementary_bits=bits[5])
    u_p = projector_from_phase(absolute, 60.0)  # 32 periods of 60 px on 1920 px

    fs = cv2.FileStorage(str(root / "caliInfo.yml"), cv2.FILE_STORAGE_READ)
    get = lambda key: fs.getNode(key).mat()  # noqa: E731
    camera = PinholeModel(K=get("M1"), dist=get("D1"), size=(1280, 1024))
    # caliInfo.yml maps camera to projector as X_p = R X_c + T: our extrinsics exactly.
    projector = PinholeModel(K=get("M4"), dist=get("D4"), size=(1920, 1080),
                             R=get("Rlp"), t=get("Tlp").ravel())
    fs.release()
    tri = triangulate(camera, projector, u_p, mask=valid)
    return {"valid": valid, "u_p": u_p, "points": tri.points, "ok": tri.valid}


def test_slmaster_decodes_the_reference_pixel_count(slmaster):
    # README: "with modulation above 10, about 214,600 pixels decode"; we take
    # the same threshold on the same frames, so the count agrees to rounding
    # of "about" (0.5 %).
    n = int(slmaster["valid"].sum())
    assert abs(n - 214_600) < 0.005 * 214_600, n


def test_slmaster_has_no_fringe_order_errors(slmaster):
    # An order error moves u_p by a whole period (60 px). The relief is smooth:
    # neighbouring camera pixels differ by ~1 projector px, so any jump over half
    # a period (30 px) between valid neighbours is an order error.
    u = slmaster["u_p"]
    for axis in (0, 1):
        du = np.abs(np.diff(u, axis=axis))
        both = np.isfinite(du)
        assert both.sum() > 200_000
        assert int((du[both] > 30).sum()) == 0


def test_slmaster_depth_range_matches_reference(slmaster):
    # README: the relief lies at 695-775 mm depth (1st-99th percentile). We get
    # 694.1 / 775.4 mm; we undistort the projector coordinate jointly with its
    # row, which moves the near end by ~0.6 mm against a projector-distortion-free
    # intersection (694.7 mm). Tolerance 1.5 mm = 0.2 % of the depth.
    pts = slmaster["points"][slmaster["ok"]]
    lo, hi = np.percentile(pts[:, 2], [1, 99])
    assert abs(lo - 695) < 1.5 and abs(hi - 775) < 1.5, (lo, hi)
    # README: "about 196 x 182 mm across" (1st-99th percentile extents); we get
    # 195.6 x 182.0 mm. "About" to 1 %.
    wx, wy = (np.diff(np.percentile(pts[:, i], [1, 99]))[0] for i in (0, 1))
    assert abs(wx - 196) < 2 and abs(wy - 182) < 2, (wx, wy)


def test_lens_4step_gives_sensible_phase():
    """A real, noisy, lossy 4-step JPEG capture without calibration (nzhagen/fpp_tools).

    Sensible means: the modulation is the README's (median ~15 gray levels), the
    wrapped phase spans the full circle, and both spatial unwrappers give a
    continuous phase over the object: neighbours that differ by more than pi after
    unwrapping are rare (< 0.5 % of neighbour pairs; JPEG blocks and the lens edges
    cause a few), and the object spans many fringes.
    """
    root = _need("lens_4step_fpp_tools")
    frames = np.stack([_read(root / f"lens_orig_{a:03d}.jpg") for a in (0, 90, 180, 270)])
    ph = phase_from_equal_steps(frames)
    med = float(np.median(ph.modulation))
    assert 10 < med < 20, med
    mask = ph.modulation > 5
    w = ph.wrapped_phase
    assert w[mask].min() < -3.0 and w[mask].max() > 3.0
    ff = unwrap_floodfill(w, mask, threshold=1.0, min_group_size=200)
    qg = unwrap_quality_guided(w, mask)
    for unwrapped in (ff.unwrapped_phase, qg):
        jumps, pairs = 0, 0
        for axis in (0, 1):
            d = np.abs(np.diff(unwrapped, axis=axis))
            fin = np.isfinite(d)
            jumps += int((d[fin] > np.pi).sum())
            pairs += int(fin.sum())
        assert pairs > 0.5 * mask.size
        assert jumps / pairs < 0.005, jumps / pairs
        span = np.nanpercentile(unwrapped, 99) - np.nanpercentile(unwrapped, 1)
        assert span > 4 * 2 * np.pi, span
