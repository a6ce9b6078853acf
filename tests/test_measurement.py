"""End to end on the virtual rig: scan and process, then compare with the rig's ground truth.

These run the product path a user runs (``fringescan scan`` then ``fringescan
process`` with the built-in graph) and compare the PLY with the rig's true
geometry. The figures they print are quoted in the issue notes.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.app.cli import main
from fringescan.devices.virtual import VirtualRig
from fringescan.processing.analysis import fit_cylinder, fit_plane, fit_sphere, radius_of_curvature
from fringescan.processing.session import Session, read_ply

pytestmark = pytest.mark.slow


def scan_and_process(tmp_path, obj: str, protocol: str, views: int = 1, step: float = 30.0):
    out = tmp_path / f"{obj}-{protocol}"
    assert main(["scan", str(out), "--object", obj, "--views", str(views), "--step-deg",
                 str(step), "--protocol", protocol, "--quiet"]) == 0
    assert main(["process", str(out), "--quiet"]) == 0
    return out


def cloud(out, view: int = 0) -> dict:
    return read_ply(out / f"view_{view:03d}" / "results" / "points.ply")


def xyz(ply: dict) -> np.ndarray:
    return np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(np.float64)


def test_cylinder_radius_thesis_setup(tmp_path):
    """The thesis's 254 mm cylinder, 4 steps at 32 px/fringe: radius by Eq. 6.1 within 0.05 %.

    The thesis reached 12.714 cm against 12.700 cm (0.11 %). Tolerance: 0.05 % of
    127 mm = 0.064 mm, from the issue. The estimator: the axis is vertical (camera
    y), so every row is the same circle in x-z; a degree-8 polynomial over +-60 mm
    about the apex (bias +0.0016 %, see the analysis tests) and r(x) of Eq. 6.1
    averaged over the central +-20 mm. Over seeds 0-3 this stays within 0.024 mm
    of 127 mm (noise ~0.01 mm from ~2x10^5 points at ~0.05 mm each), so 0.064 mm
    is a ~6 sigma bound. The protocol projects 10-bit fringes: 8-bit quantisation
    adds a fringe-locked ripple that biases Eq. 6.1 by +0.08 to +0.10 %, the
    size of the thesis's own error.
    """
    out = scan_and_process(tmp_path, "cylinder", "thesis-cylinder")
    pts = xyz(cloud(out))
    apex_x = pts[np.argmin(pts[:, 2]), 0]
    sel = pts[np.abs(pts[:, 0] - apex_x) < 60.0]
    r_eq61 = radius_of_curvature(sel[:, 0], sel[:, 2], degree=8, at=apex_x, average_over=20.0)
    fit = fit_cylinder(pts, axis_guess=np.array([0.0, 1.0, 0.0]))
    print(f"\ncylinder: Eq. 6.1 radius {r_eq61:.4f} mm ({100 * (r_eq61 / 127 - 1):+.4f} %), "
          f"cylinder fit {fit.radius:.4f} mm (rms {fit.rms:.4f} mm, {pts.shape[0]} points); "
          "truth 127.000 mm")
    assert abs(r_eq61 - 127.0) / 127.0 < 0.0005
    # The least-squares cylinder uses every point: its noise is ~0.05/sqrt(5e5) mm.
    assert abs(fit.radius - 127.0) < 0.01


def test_plane_flatness_and_sphere_diameter(tmp_path):
    """Flatness of the 400 mm plane and the 100 mm sphere's diameter error (reported).

    Bounds: the per-point noise is ~0.05 mm (see above), so the RMS plane residual
    must stay below 0.1 mm and the flatness (max - min, ~ +-4.5 sigma over 10^6
    points) below 1 mm; the sphere diameter, fitted over ~10^5 points, within
    0.05 mm.
    """
    plane = xyz(cloud(scan_and_process(tmp_path, "plane", "fast-4step")))
    pf = fit_plane(plane)
    sphere = xyz(cloud(scan_and_process(tmp_path, "sphere", "fast-4step")))
    sf = fit_sphere(sphere)
    print(f"\nplane: rms {pf.rms:.4f} mm, flatness {pf.flatness:.4f} mm over "
          f"{plane.shape[0]} points; sphere: diameter {2 * sf.radius:.4f} mm "
          f"(error {2 * sf.radius - 100:+.4f} mm), rms {sf.rms:.4f} mm")
    assert pf.rms < 0.1
    assert pf.flatness < 1.0
    assert abs(2 * sf.radius - 100.0) < 0.05


def test_bunny_against_ground_truth(tmp_path):
    """The bunny, 2 turntable views: per-pixel distance to the rig's true surface points.

    Bound: noise ~0.05 mm per point plus the depth-discontinuity filter leaving a few
    mixed pixels at silhouettes; RMS below 0.2 mm and the median below 0.1 mm.
    """
    out = scan_and_process(tmp_path, "bunny", "demo", views=2, step=90.0)
    s = Session.open(out)
    rig = VirtualRig(mesh="bunny")
    for view in (0, 1):
        ply = cloud(out, view)
        rig.set_turntable(s.views[view]["angle_deg"])
        gt = rig.ground_truth()
        rows = ply["row"].astype(int)
        cols = ply["col"].astype(int)
        truth = gt.points[rows, cols]
        ok = np.all(np.isfinite(truth), axis=1)
        d = np.linalg.norm(xyz(ply)[ok] - truth[ok], axis=1)
        rms = float(np.sqrt(np.mean(d**2)))
        coverage = ok.sum() / gt.mask.sum()
        print(f"\nbunny view {view}: {ok.sum()} points, RMS {rms:.4f} mm, median "
              f"{np.median(d):.4f} mm, 99th pct {np.percentile(d, 99):.4f} mm, "
              f"coverage {coverage:.3f} of lit pixels")
        assert (~ok).sum() < 0.001 * ok.size  # points where the rig sees no surface
        assert rms < 0.2
        assert np.median(d) < 0.1
        assert coverage > 0.9


def test_single_frame_fft_reference_plane_dome(tmp_path):
    """One 16 px frame per view, FFT phase, flood fill, Eq. 2.5 (the road-inspection mode).

    The dome is a 20 mm spherical cap on the 400 mm plane; the reference is the bare
    plane. Eq. 2.5 takes one fringe frequency f0 for the whole plane, but with the
    projector 28.6 degrees off axis the period on the plane varies by perspective:
    over the cap's +-60 mm, by ~60 sin(28.6 deg) / 1253 = 2.3 %, so heights carry a
    few per cent of scale error, and the FFT's band-pass smooths the cap's rim (a
    slope break). Bounds: median relative error within 2 % over the cap (> 5 mm),
    RMS below 0.5 mm (2.5 % of the height), the flat plane within 0.3 mm RMS.
    """
    out = tmp_path / "dome"
    assert main(["scan", str(out), "--object", "dome", "--views", "1", "--protocol",
                 "fft-single", "--reference-plane", "--quiet"]) == 0
    assert main(["process", str(out), "--quiet"]) == 0
    import cv2

    height = cv2.imread(str(out / "view_000" / "results" / "height_height.tiff"),
                        cv2.IMREAD_UNCHANGED).astype(np.float64)
    gt = VirtualRig(mesh="dome").ground_truth()
    truth = 1100.0 - gt.depth  # the plane is at the turntable axis, z = 1100 mm
    ok = gt.mask & np.isfinite(height)
    cap = ok & (truth > 5.0)
    flat = ok & (truth < 1e-6)
    err = height - truth
    rms_cap = float(np.sqrt(np.mean(err[cap] ** 2)))
    rel = float(np.median(err[cap] / truth[cap]))
    rms_flat = float(np.sqrt(np.mean(err[flat] ** 2)))
    print(f"\nFFT dome: cap RMS {rms_cap:.3f} mm, median relative {100 * rel:+.2f} %, "
          f"apex {np.nanmax(height[cap]):.2f} mm (truth 20.00), flat RMS {rms_flat:.3f} mm, "
          f"{cap.sum()} cap pixels")
    assert cap.sum() > 50_000
    assert abs(rel) < 0.02
    assert rms_cap < 0.5
    assert rms_flat < 0.3


@pytest.mark.parametrize("protocol", ["graycode-4step", "heterodyne-3f"])
def test_gray_code_and_heterodyne_sessions_process_by_their_own_graph(tmp_path, protocol,
                                                                     capsys):
    """``fringescan process`` picks the graph the protocol needs (it processed a single-camera
    ``graycode-4step`` session with the temporal graph, which refused it, exit 2), and the
    100 mm sphere comes out within the 0.05 mm of the fast-4step test above: both take 4
    steps, at a finest period of 32 px (fast-4step's) and 36 px, whose 12 % larger phase-to-
    depth factor leaves a diameter fitted over ~10^5 points far inside that bound.
    """
    from fringescan.plugins.builtin import default_graph_name

    out = scan_and_process(tmp_path, "sphere", protocol)
    expected = {"graycode-4step": "graycode", "heterodyne-3f": "heterodyne"}[protocol]
    assert default_graph_name(Session.open(out).manifest) == expected
    assert f"with graph {expected}.json" in capsys.readouterr().out
    sf = fit_sphere(xyz(cloud(out)))
    # the window's Process (process_views) makes the same choice: it ran the temporal graph
    # on heterodyne sessions, which refused them
    from fringescan.app.session_panel import process_views

    again = process_views(out)
    assert again[0]["problem"] is None and again[0]["n_points"] == cloud(out)["x"].size
    print(f"\n{protocol}: sphere diameter {2 * sf.radius:.4f} mm "
          f"(error {2 * sf.radius - 100:+.4f} mm), rms {sf.rms:.4f} mm")
    assert abs(2 * sf.radius - 100.0) < 0.05
