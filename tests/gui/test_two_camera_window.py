"""A two-camera session in the window: both cameras' frames and maps, and the rig in the 3D view.

The truths are the virtual rig's: each camera's lit-surface mask and true
projector coordinate (``VirtualRig.ground_truth(camera)``), its true models
(optical centres), and the session's own frame files. Small (160 x 128 px)
so the window test stays short.
"""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QSettings
from PySide6.QtWidgets import QApplication

from fringescan.app.cli import main
from fringescan.devices.virtual import RigConfig, VirtualRig, render_two_camera_session
from fringescan.processing.analysis import saturated_fraction
from fringescan.processing.patterns import PROTOCOLS
from fringescan.processing.session import Session, read_image

SIZE = (160, 128)
CONFIG = dict(camera_size=SIZE, camera_f_px=2835.0 * SIZE[0] / 1280,
              second_camera={"center_mm": [1200.0, 0.0, 0.0]})


@pytest.fixture(scope="module")
def stereo_session(tmp_path_factory):
    """A processed one-view two-camera session of the sphere, and the rig that rendered it."""
    rig = VirtualRig("sphere", RigConfig(**CONFIG), rng=0)
    root = tmp_path_factory.mktemp("two_camera") / "sphere"
    render_two_camera_session(rig, root, PROTOCOLS["fast-4step"], seed=1)
    assert main(["stereo", "process", str(root), "--quiet"]) == 0
    rig.set_turntable(0.0)
    return rig, root


@pytest.fixture
def window(qtbot, tmp_path):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat))
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    qtbot.waitUntil(lambda: w.viewport.plotter is not None, timeout=15000)
    qtbot.waitUntil(lambda: w.viewport.warmed, timeout=15000)
    yield w
    w.close()


def _frame(session: Session, camera: int, kind: str) -> np.ndarray:
    frames = session.views[0]["frames"]
    k = next(i for i, f in enumerate(frames) if f["camera"] == camera and f["kind"] == kind)
    return read_image(session.frame_path(0, k))


def _lit(white: np.ndarray, black: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Pixels lit by the projector: white - black above 6 sigma of the background's noise.

    sigma is measured where no ray hits the object (one pixel clear of it), so a
    noise pixel crosses the threshold with a probability of about 1e-9.
    """
    from scipy.ndimage import binary_dilation

    d = white.astype(np.float64) - black
    sigma = max(float(d[~binary_dilation(hit)].std()), 1.0)
    return d > 6 * sigma


def _off_edge_disagreement(lit: np.ndarray, mask: np.ndarray) -> int:
    """Pixels where ``lit`` and ``mask`` disagree away from the mask's 1-px boundary band
    (a pixel on the silhouette or the shadow edge is partly covered: either answer is right)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    band = binary_dilation(mask) & ~binary_erosion(mask)
    return int(((lit ^ mask) & ~band).sum())


def _inside(frustum, points: np.ndarray) -> np.ndarray:
    """Points inside a drawn frustum's pyramid (the four side planes through its apex)."""
    a, c = frustum.apex, frustum.corners
    inward = c.mean(axis=0) - a
    ok = np.ones(len(points), bool)
    for i in range(4):
        n = np.cross(c[i] - a, c[(i + 1) % 4] - a)
        n = n if n @ inward > 0 else -n
        ok &= (points - a) @ n > 0
    return ok


def test_both_cameras_frames_maps_and_the_rig(window, qtbot, stereo_session, shots):
    from fringescan.app.gui import TAB_IMAGES, TAB_VIEWPORT
    from fringescan.app.image_views import BOTH, GAP_PX, camera_phase_maps
    from fringescan.processing.stereo import absolute_phase, load_two_camera_view

    rig, root = stereo_session
    w = window
    session = Session.open(root)
    w.open_session(root)
    assert w.session_panel.object.currentText() == "sphere"  # the session's, not "bunny"
    w.tabs.setCurrentIndex(TAB_IMAGES)
    qtbot.waitUntil(lambda: w.images.session is not None and w.images.isVisible(),
                    timeout=10000)
    im = w.images
    assert im.n_cameras == 2 and im.camera.isVisible()
    n_per_camera = len(session.views[0]["frames"]) // 2
    assert im.frame.maximum() == n_per_camera - 1  # frames are counted per camera

    # ---- raw frames: each camera's own file, at its size, seen from its own viewpoint
    im.kind.setCurrentText("raw frame")
    im.frame.setValue(0)  # the white frame
    truth = [rig.ground_truth(c) for c in (0, 1)]
    lit = []
    for cam in (0, 1):
        im.camera.setCurrentIndex(cam)
        assert im.shown_cameras() == [cam]
        white = _frame(session, cam, "white")
        assert im.current.shape == (SIZE[1], SIZE[0])
        np.testing.assert_array_equal(im.current, white)
        np.testing.assert_array_equal(im.shown[cam], white)
        assert f"camera {cam + 1} frame 0: white" in im.caption.text()
        assert im.saturated == saturated_fraction(white, bit_depth=14)
        lit.append(_lit(white, _frame(session, cam, "black"), np.isfinite(truth[cam].depth)))
    for cam in (0, 1):
        own, other = truth[cam].mask, truth[1 - cam].mask
        # the lit pixels are this camera's lit surface (up to grazing-lit pixels under 6 sigma:
        # at most 1 % of it), and not the other camera's: two viewpoints, two images
        assert _off_edge_disagreement(lit[cam], own) <= 0.01 * own.sum()
        assert _off_edge_disagreement(lit[cam], other) >= 0.2 * other.sum()
    assert (truth[0].mask ^ truth[1].mask).sum() >= 0.2 * (truth[0].mask | truth[1].mask).sum()

    im.camera.setCurrentIndex(BOTH)
    whites = [_frame(session, c, "white") for c in (0, 1)]
    assert im.current.shape == (SIZE[1], 2 * SIZE[0] + GAP_PX)
    np.testing.assert_array_equal(im.current[:, :SIZE[0]], whites[0])
    np.testing.assert_array_equal(im.current[:, SIZE[0] + GAP_PX:], whites[1])
    assert np.isnan(im.current[:, SIZE[0]:SIZE[0] + GAP_PX]).all()
    assert im.hist2.isVisible() and "camera 2" in im.hist2.title and "camera 1" in im.hist.title
    for cam in (0, 1):
        assert im.saturated_by_camera[cam] == saturated_fraction(whites[cam], bit_depth=14)
        assert int(np.sum((im.hist if cam == 0 else im.hist2).y)) == whites[cam].size
    w.screenshot(shots / "two_camera_images_raw.png")

    # ---- each camera's maps, from its own absolute phase
    views = load_two_camera_view(session, 0)
    phases = [absolute_phase(v, extent_px=float(session.manifest["projector"]["width"]))
              for v in views]
    im.set_maps(0, {"cameras": [camera_phase_maps(p) for p in phases]})
    im.kind.setCurrentText("unwrapped phase")
    for cam in (0, 1):
        im.camera.setCurrentIndex(cam)
        np.testing.assert_array_equal(im.current, phases[cam].phase)
        # phase = 2 pi u_p / P: the map is this camera's projector coordinate. The phase noise
        # here is ~0.05 projector px and an order error 32 px (the finest period): 1 px
        # separates "the right camera's map, unwrapped" from anything else.
        u = im.current * phases[cam].period_px / (2 * np.pi)
        ok = phases[cam].valid & truth[cam].mask
        assert ok.sum() > 100
        assert np.median(np.abs(u[ok] - truth[cam].projector_uv[..., 0][ok])) < 1.0
        other = phases[cam].valid & truth[1 - cam].mask
        assert np.median(np.abs(u[other] - truth[1 - cam].projector_uv[..., 0][other])) > 1.0
    im.kind.setCurrentText("mask")
    im.camera.setCurrentIndex(BOTH)
    np.testing.assert_array_equal(im.current[:, :SIZE[0]] == 1.0, phases[0].valid)
    np.testing.assert_array_equal(im.current[:, SIZE[0] + GAP_PX:] == 1.0, phases[1].valid)
    im.kind.setCurrentText("wrapped phase")
    w.screenshot(shots / "two_camera_images_wrapped.png")

    # ---- the rig in the 3D view, in the clouds' frame
    w.tabs.setCurrentIndex(TAB_VIEWPORT)
    qtbot.waitUntil(lambda: "view_000" in w.viewport.actor_names(), timeout=15000)
    assert not w.show_rig_action.isChecked() and w.rig is None  # off by default
    w.show_rig_action.trigger()
    assert w.show_rig_action.isChecked() and w.rig is not None
    models = (rig.camera_model(0), rig.camera_model(1), rig.projector_model())
    assert [f.label.split(" (")[0] for f in w.rig.frustums] == ["camera 1", "camera 2",
                                                                 "projector"]
    for f, m in zip(w.rig.frustums, models, strict=True):
        np.testing.assert_allclose(f.apex, -m.R.T @ m.t, atol=1e-6)  # calibration text: 1e-6
    actors = w.viewport.plotter.renderer.actors
    assert {"rig_camera_1", "rig_camera_2", "rig_projector", "rig-labels"} <= set(actors)
    assert "rig_axis" not in actors  # the virtual two-camera calibration has no turntable axis
    # the cloud is drawn in the frame of the frustums: both cameras saw every point of it
    pts = np.asarray(w.viewport.dataset("view_000").points)
    assert len(pts) > 100
    for f in w.rig.frustums[:2]:
        assert _inside(f, pts).all(), f.label
    # and each frustum reaches the cloud's depth (the working point is its centre)
    centre = pts.mean(axis=0)
    for f, m in zip(w.rig.frustums, models, strict=True):
        assert abs(f.depth_mm - m.to_device(centre)[2]) < np.ptp(pts, axis=0).max()
    w.viewport.set_standard_view("isometric", render=False)
    w.viewport.plotter.renderer.ResetCamera()  # the rig and the cloud
    QApplication.processEvents()
    w.screenshot(shots / "two_camera_rig.png")
    view = w.project().view  # the project keeps the rig's and the camera box's choice
    assert view["show_rig"] is True and view["image_camera"] == BOTH
    w.show_rig(False)
    assert w.rig is None and not w.show_rig_action.isChecked()
    assert not {"rig_camera_1", "rig-labels"} & set(w.viewport.plotter.renderer.actors)

    # closing the session: the camera box goes (a one-camera view has none)
    im.set_session(None)
    assert im.n_cameras == 1 and not im.camera.isVisible()


def test_one_camera_session_keeps_its_images_tab_and_shows_its_rig_with_the_axis(
        window, qtbot, tmp_path, shots):
    from fringescan.app.gui import TAB_IMAGES, TAB_VIEWPORT
    from fringescan.devices.rig import save_rig_file, virtual_rig_spec

    cfg = {"camera_size": list(SIZE), "camera_f_px": CONFIG["camera_f_px"], "projector_bits": 8}
    save_rig_file(tmp_path / "rig.yml", virtual_rig_spec("sphere", 0, cfg))
    root = tmp_path / "one"
    assert main(["scan", str(root), "--rig", str(tmp_path / "rig.yml"), "--views", "1",
                 "--protocol", "demo", "--quiet"]) == 0
    w = window
    w.open_session(root)
    w.tabs.setCurrentIndex(TAB_IMAGES)
    qtbot.waitUntil(lambda: w.images.session is not None and w.images.isVisible(),
                    timeout=10000)
    im = w.images
    assert im.n_cameras == 1 and not im.camera.isVisible() and not im.hist2.isVisible()
    session = Session.open(root)
    assert im.frame.maximum() == len(session.views[0]["frames"]) - 1
    im.kind.setCurrentText("raw frame")
    im.frame.setValue(2)
    np.testing.assert_array_equal(im.current, read_image(session.frame_path(0, 2)))
    assert im.caption.text().startswith("view 0 frame 2: fringe")
    assert im.hist.title == "histogram of the raw frame"

    w.show_rig(True)
    truth = RigConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    rig = VirtualRig("sphere", truth, rng=0)
    assert [f.label.split(" (")[0] for f in w.rig.frustums] == ["camera 1", "projector"]
    for f, m in zip(w.rig.frustums, (rig.camera_model(0), rig.projector_model()), strict=True):
        np.testing.assert_allclose(f.apex, m.center, atol=1e-6)
    # the axis: through the calibrated point, along the calibrated direction, labelled
    a, b = w.rig.axis
    np.testing.assert_allclose((a + b) / 2, truth.turntable_axis_point_mm, atol=1e-6)
    np.testing.assert_allclose(np.cross(a - b, truth.turntable_axis_direction), 0, atol=1e-6)
    assert "rig_axis" in w.viewport.plotter.renderer.actors
    assert w.rig.labels()[1][-1] == "turntable axis"
    w.tabs.setCurrentIndex(TAB_VIEWPORT)
    w.viewport.set_standard_view("isometric", render=False)
    w.viewport.plotter.renderer.ResetCamera()  # frame the rig (no cloud here)
    w.screenshot(shots / "one_camera_rig.png")
