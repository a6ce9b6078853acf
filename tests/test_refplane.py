"""Reference-plane calibration from box patterns (thesis chapter 5) on the virtual rig.

Truth: each projector square is carried through the rig's true projector and camera
models onto the plane z = 1100 mm and into the camera. A centroid estimator measures
the *area centroid* of the imaged square (a quadrilateral under perspective), so that
is the position truth; its offset from the image of the square's centre is the
second-order perspective bias, which the parameter tolerances account for separately.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import VirtualRig
from fringescan.processing.patterns import box_centres, checker_pattern
from fringescan.processing.refplane import (
    anchor_in_image,
    anchor_pattern,
    box_centres_in_image,
    calibrate_reference_plane,
    corner_spacing_regularity,
    fit_rectifying_transform,
    match_box_grid,
    reference_plane_parameters,
)

PLANE_Z = 1100.0  # the 'plane' mesh lies in the turntable-axis plane
PERIOD = 16.0  # the fft-single protocol's period


@pytest.fixture(scope="module")
def rig():
    return VirtualRig("plane", rng=0)


def _to_camera(rig, uv_proj):
    """Projector pixels -> plane z = PLANE_Z -> camera pixels (true models)."""
    prj, cam = rig.projector_model(), rig.camera_model()
    d = prj.rays(uv_proj)
    lam = (PLANE_Z - prj.center[2]) / d[..., 2]
    return cam.project(prj.center + lam[..., None] * d)


def _area_centroid(quad):
    """Area centroid of quadrilaterals (..., 4, 2) by the shoelace formula."""
    x, y = quad[..., 0], quad[..., 1]
    xn, yn = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    cr = x * yn - xn * y
    a = cr.sum(-1) / 2
    return np.stack([((x + xn) * cr).sum(-1), ((y + yn) * cr).sum(-1)], -1) / (6 * a[..., None])


def _true_homography(rig):
    """Camera -> projector homography of the plane, from noise-free points."""
    import cv2

    g = np.array([[u, v] for u in np.linspace(500, 1500, 9) for v in np.linspace(150, 950, 7)])
    H, _ = cv2.findHomography(_to_camera(rig, g), g, 0)
    return H / H[2, 2]


def _capture(rig, s):
    size = rig.projector_model().size
    box = rig.render(checker_pattern(s, size=size))
    apat, acentre = anchor_pattern(s, size=size)
    white = rig.render(np.ones((size[1], size[0])))
    return box, rig.render(apat), acentre, white


@pytest.mark.parametrize("s", [8, 16, 32])
def test_box_centres_and_transform(rig, s):
    cam, prj = rig.camera_model(), rig.projector_model()
    box, anchor, acentre, white = _capture(rig, s)
    valid = white > 0.5 * np.median(white)
    found = box_centres_in_image(box, valid=valid)
    cpts, ppts = match_box_grid(found, s, anchor_in_image(anchor), acentre)
    assert len(cpts) == len(found)  # every detection sits on the lattice

    # Count: bright squares whose imaged corners are all in the image and on the plane,
    # 4 px (the erosion + dilation reach of the detector) from the edge of either.
    allc = box_centres(s, prj.size)
    ij = np.round((allc - (s - 1) / 2) / s).astype(int)
    bright = allc[ij.sum(1) % 2 == 0]
    off = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * s / 2.0
    quads = _to_camera(rig, bright[:, None, :] + off)
    from scipy import ndimage

    inner = ndimage.binary_erosion(valid, iterations=4, border_value=0)
    q = np.round(quads).astype(int)
    ok = np.all((q[..., 0] >= 0) & (q[..., 0] < cam.width) & (q[..., 1] >= 0)
                & (q[..., 1] < cam.height), axis=1)
    ok[ok] = np.all(inner[q[ok][..., 1], q[ok][..., 0]], axis=1)
    n_truth = int(ok.sum())
    # Squares near the plane's edge may fall either side of the 4 px margin: allow one
    # row of them along the perimeter of the field (~2 (rows + cols) / 2 bright squares).
    rows = cam.height / (1.1 * s) + cam.width / (1.1 * s)
    assert abs(len(cpts) - n_truth) <= rows, (len(cpts), n_truth)

    # Positions against the area centroid of each imaged square.
    key = {tuple(p): i for i, p in enumerate(bright)}
    idx = np.array([key[tuple(p)] for p in ppts])
    truth = _area_centroid(quads[idx])
    err = np.linalg.norm(cpts - truth, axis=1)
    n_side = s * cam.K[0, 0] / prj.K[0, 0] * np.hypot(600, 1100) / PLANE_Z  # cam px per side
    # Each edge's threshold crossing is quantised to the pixel grid with up to 0.5 px
    # error per row, roughly independent over the n rows of an edge: rms 0.5/sqrt(n);
    # the max within 3 x that.
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"\n{s} px squares: {len(cpts)} found ({n_truth} in view), centre error rms "
          f"{rms:.3f} max {err.max():.3f} cam px (bound {0.5 / np.sqrt(n_side):.3f})")
    assert rms < 0.5 / np.sqrt(n_side)
    assert err.max() < 1.5 / np.sqrt(n_side)

    # Least squares: the fitted transform's residual cannot exceed the true homography's.
    H = _true_homography(rig)
    q3 = np.c_[cpts, np.ones(len(cpts))] @ H.T
    rms_true = float(np.sqrt(np.mean(np.sum((q3[:, :2] / q3[:, 2:] - ppts) ** 2, axis=1))))
    for model in ("homography", "homography+radial"):
        t = fit_rectifying_transform(cpts, ppts, model=model, centre=cam.K[:2, 2])
        assert t.rms_px <= rms_true * (1 + 1e-9) + 1e-12
    # The rig has no lens distortion: the fitted radial term moves the field corner
    # (r = radius) by k1 * radius, which must stay within the centre error.
    assert abs(t.k1) * t.radius < 3 * rms
    # Line-fit residuals per axis <= the 2-D rms, inflated by sqrt(n / (n - 2)) <= sqrt(3).
    reg = corner_spacing_regularity(t.apply(cpts), s)
    print(f"rectifying rms {t.rms_px:.4f} proj px, spacing std {reg['std_px']:.4f} px "
          f"(thesis 0.75 px), period {reg['period_px']:.4f} px, k1 {t.k1:.2e}")
    assert reg["std_px"] <= np.sqrt(3) * t.rms_px
    assert abs(reg["period_px"] - s) < 3 * t.rms_px / np.sqrt(reg["n_lines"])


def _params(rig, cpts, ppts, **scale):
    cam, prj = rig.camera_model(), rig.projector_model()
    t = fit_rectifying_transform(cpts, ppts)
    return reference_plane_parameters(t, camera_K=cam.K, projector_K=prj.K, period_px=PERIOD,
                                      camera_points=cpts, **scale)


def _worst_case(rig, cpts, ppts, e_p, **scale):
    """First-order worst case of each parameter over all point-error fields of rms e_p.

    The fit is h = argmin |r(h)|^2 (8 homography entries, r in projector px), so an
    error field dr moves h by (J^T J)^-1 J^T dr, and a parameter by g^T of that with
    g = dp/dh. By Cauchy-Schwarz, over all fields with |dr| = e_p sqrt(N) the largest
    change is e_p sqrt(N) sqrt(g^T (J^T J)^-1 g).
    """
    from fringescan.processing.refplane import RectifyingTransform

    cam, prj = rig.camera_model(), rig.projector_model()
    t = fit_rectifying_transform(cpts, ppts)
    h0 = t.H.ravel()[:8]

    def mapped(h):
        H = np.append(h, 1.0).reshape(3, 3)
        q = np.c_[cpts, np.ones(len(cpts))] @ H.T
        return (q[:, :2] / q[:, 2:]).ravel()

    def params(h):
        H = np.append(h, 1.0).reshape(3, 3)
        tr = RectifyingTransform(H, 0.0, t.centre, t.radius, t.residuals, t.model)
        p = reference_plane_parameters(tr, camera_K=cam.K, projector_K=prj.K,
                                       period_px=PERIOD, camera_points=cpts, **scale)
        return np.array([p["L_mm"], p["D_mm"], p["f0_per_mm"], p["projector_distance_mm"]])

    steps = 1e-6 * np.maximum(np.abs(h0), 1e-9)
    J = np.empty((2 * len(cpts), 8))
    G = np.empty((4, 8))
    for i in range(8):
        dh = np.zeros(8)
        dh[i] = steps[i]
        J[:, i] = (mapped(h0 + dh) - mapped(h0 - dh)) / (2 * steps[i])
        G[:, i] = (params(h0 + dh) - params(h0 - dh)) / (2 * steps[i])
    C = np.linalg.inv(J.T @ J)
    bound = e_p * np.sqrt(len(cpts)) * np.sqrt(np.einsum("ki,ij,kj->k", G, C, G))
    return dict(zip(("L_mm", "D_mm", "f0_per_mm", "projector_distance_mm"), bound, strict=True))


@pytest.mark.parametrize("s", [8, 32])
def test_parameters_against_rig(rig, s):
    """L, D, f0 from images + one known length, vs the rig's true geometry.

    Tolerance: the first-order worst case (`_worst_case`) over all error fields as
    large as the measured one, e_p = rms |H_true(camera centre) - projector centre|,
    plus 10 % for the linearisation.
    """
    cam = rig.camera_model()
    truth = rig.reference_plane_parameters(PERIOD)
    box, anchor, acentre, white = _capture(rig, s)
    found = box_centres_in_image(box, valid=white > 0.5 * np.median(white))
    cpts, ppts = match_box_grid(found, s, anchor_in_image(anchor), acentre)
    H = _true_homography(rig)
    q = np.c_[cpts, np.ones(len(cpts))] @ H.T
    e_p = float(np.sqrt(np.mean(np.sum((q[:, :2] / q[:, 2:] - ppts) ** 2, axis=1)) / 2))
    D_tape = float(np.linalg.norm(rig.config.projector_center_mm))  # a tape measure
    mm_px = PLANE_Z / cam.K[0, 0]  # a ruler on the plane would give this scale
    slant = float(np.linalg.norm(np.subtract(rig.config.projector_target_mm,
                                             rig.config.projector_center_mm)))
    truth = dict(truth, projector_distance_mm=slant)  # thesis Fig. 5.11, similar triangles
    for scale in ({"baseline_mm": D_tape}, {"mm_per_camera_px": mm_px}):
        p = _params(rig, cpts, ppts, **scale)
        bound = _worst_case(rig, cpts, ppts, e_p, **scale)
        name = next(iter(scale))
        for key, b in bound.items():
            tol = 1.1 * b + 1e-9 * truth[key]
            print(f"{s} px, {name}: {key} {p[key]:.6g} (truth {truth[key]:.6g}, "
                  f"{100 * (p[key] / truth[key] - 1):+.4f} %, tol {100 * tol / truth[key]:.4f} %)")
            assert abs(p[key] - truth[key]) <= tol
        assert p["phase_sign"] == truth["phase_sign"]


@pytest.mark.slow
def test_dome_heights_with_calibrated_parameters(tmp_path):
    """Eq. 2.5 heights of the dome with parameters from box images (16 px squares).

    The scan and processing are the CLI's (as test_measurement's reference-plane test);
    only manifest["reference_plane"] is replaced by the calibration. Eq. 2.5 is exact in
    the parameters, so the heights with the calibrated parameters must equal those with
    the true ones re-mapped through Omega = 2 pi f0 D Z / (L - Z); and the cap RMS
    against the truth can grow over the true-parameter RMS by at most the change of
    height at the cap's 20 mm (triangle inequality).
    """
    import cv2

    from fringescan.app.cli import main
    from fringescan.processing.geometry import height_from_phase
    from fringescan.processing.session import Session

    out = tmp_path / "dome"
    assert main(["scan", str(out), "--object", "dome", "--views", "1", "--protocol",
                 "fft-single", "--reference-plane", "--quiet"]) == 0
    hpath = out / "view_000" / "results" / "height_height.tiff"

    def heights():
        assert main(["process", str(out), "--quiet"]) == 0
        return cv2.imread(str(hpath), cv2.IMREAD_UNCHANGED).astype(np.float64)

    h_true = heights()
    true = dict(Session.open(out).manifest["reference_plane"])
    # The calibration replaces the rig's true parameters in the session (16 px squares,
    # the baseline as the one known length).
    assert main(["calibrate", "reference-plane", "--virtual", "--square-px", "16",
                 "--session", str(out)]) == 0
    mine = Session.open(out).manifest["reference_plane"]
    assert mine["source"] != true["source"]
    h_mine = heights()

    omega = 2 * np.pi * true["f0_per_mm"] * true["D_mm"] * h_true / (true["L_mm"] - h_true)
    remap = height_from_phase(omega, mine["L_mm"], mine["D_mm"], mine["f0_per_mm"])
    fin = np.isfinite(h_true)
    assert np.allclose(h_mine[fin], remap[fin], atol=1e-4)  # float32 TIFF of <= 25 mm

    gt = VirtualRig(mesh="dome").ground_truth()
    z = PLANE_Z - gt.depth
    ok = gt.mask & np.isfinite(h_mine) & np.isfinite(h_true)
    cap = ok & (z > 5.0)
    rms_t = float(np.sqrt(np.mean((h_true - z)[cap] ** 2)))
    rms_m = float(np.sqrt(np.mean((h_mine - z)[cap] ** 2)))
    dz20 = abs(float(height_from_phase(2 * np.pi * true["f0_per_mm"] * true["D_mm"] * 20.0
                                       / (true["L_mm"] - 20.0), mine["L_mm"], mine["D_mm"],
                                       mine["f0_per_mm"])) - 20.0)
    print(f"\ndome cap RMS: calibrated {rms_m:.3f} mm, true parameters {rms_t:.3f} mm "
          f"(height change at 20 mm: {dz20:.4f} mm)")
    assert rms_m <= rms_t + dz20 + 1e-6


def test_blank_image_is_refused():
    with pytest.raises(ValueError, match="no contrast"):
        box_centres_in_image(np.full((64, 80), 500.0), what="box_16.png")
    with pytest.raises(ValueError, match="nothing stands out"):
        anchor_in_image(np.zeros((64, 80)))


def test_too_few_squares_says_how_many():
    img = checker_pattern(8, size=(40, 24)) * 1000.0 + 50.0  # 3 x 1 inner squares
    with pytest.raises(ValueError, match=r"found \d+ bright squares, need at least 8.*smaller"):
        box_centres_in_image(img, what="box_32.png")
    with pytest.raises(ValueError, match="exactly one scale"):
        reference_plane_parameters(np.eye(3), camera_K=np.eye(3), projector_K=np.eye(3),
                                   period_px=16)
    with pytest.raises(ValueError, match="too few"):
        fit_rectifying_transform(np.zeros((5, 2)), np.zeros((5, 2)))


def test_cli_reference_plane_bad_input(tmp_path, capsys):
    import cv2

    from fringescan.app.cli import main

    cv2.imwrite(str(tmp_path / "box.png"), np.full((60, 80), 40, np.uint8))
    cv2.imwrite(str(tmp_path / "anchor.png"), np.full((60, 80), 40, np.uint8))
    args = ["calibrate", "reference-plane", "--images", str(tmp_path)]
    assert main(args) == 2
    assert "--camera-f-px" in capsys.readouterr().err
    assert main(args + ["--camera-f-px", "2835", "--projector-f-px", "2400",
                        "--baseline-mm", "600"]) == 2
    assert "box image (16 px): no contrast" in capsys.readouterr().err


def test_calibration_rejects_a_damaged_square(rig):
    """A square half hidden (dirt on the plane) moves its centroid by ~s/4 = 4.5 px;
    the single outlier pass must drop it and leave the parameters of the clean run."""
    cam, prj = rig.camera_model(), rig.projector_model()
    box, anchor, _, white = _capture(rig, 16)
    kw = dict(camera_K=cam.K, projector_K=prj.K, projector_size=prj.size, period_px=PERIOD,
              baseline_mm=600.0, white_image=white)
    clean, rep0 = calibrate_reference_plane(box, anchor, 16, **kw)
    c = box_centres_in_image(box)
    u, v = np.round(c[np.argmin(np.linalg.norm(c - [700, 500], axis=1))]).astype(int)
    damaged = box.copy()
    damaged[v - 12:v + 12, u - 12:u] = damaged[v - 12:v + 12, u - 12:u].min()
    p, rep = calibrate_reference_plane(damaged, anchor, 16, **kw)
    assert rep["n_rejected"] >= 1 and rep["n_squares"] >= rep0["n_squares"] - 2
    # One of ~950 squares, after rejection: the fit moves by far less than its rms.
    assert abs(p["L_mm"] - clean["L_mm"]) < 1e-3 * clean["L_mm"] * rep0["rms_px"]
