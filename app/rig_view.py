"""The rig in the 3D view: each camera's and the projector's frustum, and the turntable axis.

The geometry is pure numpy (:func:`frustum`, :func:`rig_geometry`,
:func:`session_rig`): line segments in millimetres in the frame the 3D view
draws the clouds in, which is camera 1's frame (the world frame of
``docs/CONVENTIONS.md``). The viewport draws each view's cloud there too: by
the turntable it is turned back to the object pose of angle 0 *about an axis
given in camera 1's frame* (:func:`fringescan.app.viewport.cloud_in_object_frame`),
and a stitched session places its views in the reference view's frame, which is
the same object pose (the reference view keeps its turntable prior). So the
frustums drawn here are where the devices stood when the object was at angle 0.

:func:`draw_rig` hands the segments and labels to a pyvista plotter (imported
inside it); :func:`remove_rig` takes them away. Nothing here imports Qt.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from fringescan.processing.camera import PinholeModel

__all__ = ["DEFAULT_DEPTH_MM", "RIG_COLOURS", "Frustum", "RigGeometry", "draw_rig", "frustum",
           "image_corners", "remove_rig", "rig_geometry", "session_rig"]

#: Depth of the frustums' far rectangle (mm along each device's optical axis) when
#: neither a turntable axis nor a working point says where the object is.
DEFAULT_DEPTH_MM = 1000.0

#: Line colours: camera 1, camera 2, projector, turntable axis.
RIG_COLOURS = {"camera 1": "#1f5fbf", "camera 2": "#2ca02c", "projector": "#d62728",
               "turntable axis": "#7f3fbf"}


def image_corners(size: tuple[int, int]) -> np.ndarray:
    """The outer corners of an image of ``(width, height)`` pixels, ``(4, 2)`` as ``(u, v)``.

    Pixel centres are at integer coordinates, so the image's outer edge runs at
    ``-0.5`` and ``W - 0.5`` / ``H - 0.5``. Order: top left, top right, bottom
    right, bottom left.

    Examples
    --------
    >>> image_corners((4, 2)).tolist()
    [[-0.5, -0.5], [3.5, -0.5], [3.5, 1.5], [-0.5, 1.5]]
    """
    w, h = (int(v) for v in size)
    if w <= 0 or h <= 0:
        raise ValueError(f"an image size must be positive (width, height), got {size}")
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


class Frustum(NamedTuple):
    """One device's viewing pyramid, in the world (camera 1's) frame, mm.

    Attributes
    ----------
    label : str
    apex : (3,) float64
        The optical centre ``-R^T t``.
    corners : (4, 3) float64
        Where the rays through the image's outer corners (:func:`image_corners`)
        reach ``depth_mm`` along the device's optical axis (device ``z``).
    depth_mm : float
    segments : (8, 2, 3) float64
        Apex to each corner, then the far rectangle's four edges.
    colour : str
    """

    label: str
    apex: np.ndarray
    corners: np.ndarray
    depth_mm: float
    segments: np.ndarray
    colour: str


def frustum(model: PinholeModel, depth_mm: float, *, label: str = "", colour: str = "#000000"
            ) -> Frustum:
    """The frustum of a pinhole camera or projector out to ``depth_mm``.

    Parameters
    ----------
    model : PinholeModel
        Intrinsics, size and pose ``X_dev = R X_world + t`` (mm).
    depth_mm : float
        Depth of the far rectangle along the device's optical axis (its ``z``), mm.
    label, colour : str

    Returns
    -------
    Frustum

    Raises
    ------
    ValueError
        If ``depth_mm`` is not finite and positive.

    Notes
    -----
    Each corner ray is the undistorted normalised coordinate of the image
    corner (:meth:`PinholeModel.pixel_to_normalized`), so a corner projects
    back onto its image corner through the full model, distortion included;
    without distortion it is ``K^-1 (u, v, 1)`` scaled to ``z = depth``.

    Examples
    --------
    >>> cam = PinholeModel(K=[[100, 0, 1.5], [0, 100, 0.5], [0, 0, 1]], size=(4, 2))
    >>> f = frustum(cam, 200.0)
    >>> f.apex.tolist(), f.corners[0].round(9).tolist()
    ([0.0, 0.0, 0.0], [-4.0, -2.0, 200.0])
    """
    d = float(depth_mm)
    if not np.isfinite(d) or d <= 0:
        raise ValueError(f"a frustum's depth must be finite and > 0 mm, got {depth_mm}")
    xn = model.pixel_to_normalized(image_corners(model.size))
    device = np.column_stack([xn * d, np.full(4, d)])
    corners = model.to_world(device)
    apex = model.center
    rim = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    segments = np.array([(apex, c) for c in corners] + rim, dtype=np.float64)
    return Frustum(label, apex, corners, d, segments, colour)


class RigGeometry(NamedTuple):
    """What :func:`draw_rig` draws.

    Attributes
    ----------
    frustums : list of Frustum
        Camera 1, camera 2 (two-camera rigs), the projector (when calibrated).
    axis : (2, 3) float64 or None
        The turntable axis as a segment centred on its calibrated point, mm.
    frame : str
        The frame of every coordinate.
    notes : list of str
        How the depths were chosen, and what is missing (no projector, no axis).
    """

    frustums: list
    axis: np.ndarray | None
    frame: str
    notes: list

    def labels(self) -> tuple[np.ndarray, list[str]]:
        """Label positions ``(n, 3)`` mm (each apex, the axis's top end) and their texts."""
        pts = [f.apex for f in self.frustums]
        texts = [f.label for f in self.frustums]
        if self.axis is not None:
            pts.append(self.axis[0])
            texts.append("turntable axis")
        return np.asarray(pts, dtype=np.float64).reshape(-1, 3), texts


def rig_geometry(cameras: Sequence[PinholeModel], projector: PinholeModel | None = None, *,
                 axis_point: np.ndarray | None = None, axis_direction: np.ndarray | None = None,
                 working_point: np.ndarray | None = None,
                 axis_length_mm: float | None = None) -> RigGeometry:
    """The frustums of a rig's cameras and projector and its turntable axis, in camera 1's frame.

    Parameters
    ----------
    cameras : sequence of PinholeModel
        Camera 1 (``R = I, t = 0``: the world frame) and, for a two-camera rig,
        camera 2 (``X_2 = R X_1 + T``).
    projector : PinholeModel, optional
        ``X_p = R X_1 + T``.
    axis_point, axis_direction : (3,) arrays, optional
        The calibrated turntable axis in camera 1's frame (mm; any length).
    working_point : (3,) array, optional
        Where the object is (mm), e.g. the centre of the shown clouds; used
        when there is no turntable axis.
    axis_length_mm : float, optional
        Length of the drawn axis; default 0.4 of camera 1's distance to the axis point.

    Returns
    -------
    RigGeometry

    Raises
    ------
    ValueError
        No camera; camera 1 not the world frame; a direction of zero length; the
        working point behind a device (its frustum would point away from the object).

    Notes
    -----
    Each frustum reaches the depth of the working point in that device's frame
    (the turntable axis point when calibrated, else ``working_point``, else
    :data:`DEFAULT_DEPTH_MM` along camera 1's axis), so all end around the object.
    """
    cams = list(cameras)
    if not cams:
        raise ValueError("a rig needs at least one camera")
    if not (np.allclose(cams[0].R, np.eye(3)) and np.allclose(cams[0].t, 0)):
        raise ValueError("camera 1 must be the world frame (R = I, t = 0): the 3D view draws "
                         "the clouds in camera 1's frame")
    notes = []
    axis = None
    if axis_point is not None and axis_direction is not None:
        c = np.asarray(axis_point, dtype=np.float64).reshape(3)
        d = np.asarray(axis_direction, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n == 0:
            raise ValueError(f"the turntable axis direction has no length: {d.tolist()}")
        d = d / n
        length = (0.4 * float(np.linalg.norm(c)) if axis_length_mm is None
                  else float(axis_length_mm))
        # the label end is the one towards the image top (camera y down)
        up = -d if d[1] > 0 else d
        axis = np.array([c + up * length / 2, c - up * length / 2])
        target = c
        notes.append("frustums reach the turntable axis point's depth")
    elif working_point is not None:
        target = np.asarray(working_point, dtype=np.float64).reshape(3)
        notes.append("no turntable axis calibrated; frustums reach the shown clouds' depth")
    else:
        target = np.array([0.0, 0.0, DEFAULT_DEPTH_MM])
        notes.append(f"no turntable axis and nothing shown: frustums {DEFAULT_DEPTH_MM:g} mm "
                     "deep")
    devices = [(f"camera {i + 1}", m) for i, m in enumerate(cams)]
    if projector is not None:
        devices.append(("projector", projector))
    else:
        notes.append("the calibration has no projector")
    frusta = []
    for name, m in devices:
        depth = float(m.to_device(target)[2])
        if not np.isfinite(depth) or depth <= 0:
            raise ValueError(f"the object ({np.round(target, 1).tolist()} mm) is behind "
                             f"{name} (depth {depth:.1f} mm): check the calibration's pose")
        label = f"{name} ({m.width}x{m.height} px, f {m.K[0, 0]:.0f} px)"
        frusta.append(frustum(m, depth, label=label, colour=RIG_COLOURS.get(name, "#000000")))
    return RigGeometry(frusta, axis, "camera 1's frame (world), mm", notes)


def session_rig(session: Any, working_point: np.ndarray | None = None) -> RigGeometry:
    """The rig of a session folder (or an open ``Session``) from its calibration.

    A two-camera session (manifest ``cameras``) reads its
    :class:`~fringescan.processing.calibration_io.TwoCameraCalibration`; a
    one-camera session its camera-projector
    :class:`~fringescan.processing.session.Calibration`. The turntable axis
    comes from the calibration file when it has one.

    Raises
    ------
    SessionError
        No calibration (named by the session's own message).
    ValueError
        As :func:`rig_geometry`.
    """
    from fringescan.processing.session import Session, SessionError
    from fringescan.processing.stereo import is_two_camera_manifest, two_camera_calibration

    if isinstance(session, (str, os.PathLike)):
        session = Session.open(session)
    axis_point = axis_direction = None
    if is_two_camera_manifest(session.manifest):
        cal2 = two_camera_calibration(session)
        cameras, projector = [cal2.camera1, cal2.camera2], cal2.projector
        try:  # the same file read as camera 1 + projector holds the axis, if any
            cal = session.calibration
            axis_point, axis_direction = cal.turntable_axis_point, cal.turntable_axis_direction
        except (SessionError, ValueError, KeyError):
            pass
    else:
        cal = session.calibration
        cameras, projector = [cal.camera], cal.projector
        axis_point, axis_direction = cal.turntable_axis_point, cal.turntable_axis_direction
    return rig_geometry(cameras, projector, axis_point=axis_point,
                        axis_direction=axis_direction, working_point=working_point)


def draw_rig(plotter: Any, geometry: RigGeometry, prefix: str = "rig",
             visible: bool = True) -> list[str]:
    """Add the rig's lines and labels to a pyvista plotter; returns the actor names.

    One line actor per device (``<prefix>_camera_1`` ...), the axis
    (``<prefix>_axis``) and the labels (``<prefix>-labels``); none is pickable,
    so picking and the edit tools see only clouds and meshes. Replaces an
    earlier rig of the same prefix. Does not render.
    """
    import pyvista as pv

    names = []
    items = [(f.label.split(" (")[0], f.segments, f.colour) for f in geometry.frustums]
    if geometry.axis is not None:
        items.append(("axis", geometry.axis[None], RIG_COLOURS["turntable axis"]))
    for key, segs, colour in items:
        segs = np.asarray(segs, dtype=np.float64).reshape(-1, 2, 3)
        pts = segs.reshape(-1, 3)
        cells = np.column_stack([np.full(len(segs), 2), np.arange(0, 2 * len(segs), 2),
                                 np.arange(1, 2 * len(segs), 2)]).ravel()
        lines = pv.PolyData(pts, lines=cells)
        name = f"{prefix}_{key.replace(' ', '_')}"
        actor = plotter.add_mesh(lines, color=colour, line_width=2.0, name=name,
                                 pickable=False, reset_camera=False, render=False,
                                 show_scalar_bar=False)
        actor.SetVisibility(bool(visible))
        names.append(name)
    pts, texts = geometry.labels()
    # pyvista names the labels' actor "<name>-labels"
    actor = plotter.add_point_labels(pts, texts, name=prefix, font_size=12, show_points=False,
                                     shape_opacity=0.6, always_visible=True,
                                     reset_camera=False, render=False)
    actor.SetVisibility(bool(visible))
    names.append(f"{prefix}-labels")
    return names


def remove_rig(plotter: Any, names: Sequence[str]) -> None:
    """Remove the actors :func:`draw_rig` added (does not render)."""
    for name in names:
        plotter.remove_actor(name, render=False)
