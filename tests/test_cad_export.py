"""Exports you can trust in CAD (issue 12, item 1): every shell in STEP with a read-back check,
the resolution chosen, the object frame, the fill marked in PLY / OBJ / GLB."""

from __future__ import annotations

import json
import struct

import numpy as np
import open3d as o3d
import pytest

from fringescan.processing.export import (
    GLTF_FROM_Z_UP,
    check_step,
    export_mesh,
    object_frame,
    read_ply_mesh,
    read_step_properties,
    transform_mesh,
    write_step,
)
from fringescan.processing.meshing import (
    Mesh,
    decimate_components,
    mesh_properties,
)


def _box(size: float, offset) -> Mesh:
    m = o3d.geometry.TriangleMesh.create_box(size, size, size)
    out = Mesh.from_open3d(m)
    out.vertices = out.vertices + np.asarray(offset, float)
    return out


def _join(*meshes: Mesh) -> Mesh:
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.vstack([m.vertices for m in meshes]),
                np.vstack([m.triangles + o for m, o in zip(meshes, offs, strict=True)]))


@pytest.fixture(scope="module")
def two_shapes() -> Mesh:
    """A 10 mm cube (1000 mm^3, 600 mm^2 exactly) and a sphere (180 facets) 40 mm beside it."""
    sphere = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(8.0, 10))
    sphere.vertices = sphere.vertices + [40.0, 0, 0]
    return _join(_box(10.0, [0, 0, 0]), sphere)


def test_step_keeps_every_component(tmp_path, two_shapes):
    """Two disjoint closed shapes: two solids, every triangle a face, and the read-back volume
    and area equal to the mesh's within 0.1 % (a faceted solid has exactly the polyhedron's
    volume and area; OpenCascade integrates planar faces to ~1e-12). The cube alone checks the
    absolute figure: 1000 mm^3."""
    props = mesh_properties(two_shapes)
    assert props["components"] == 2
    files = export_mesh(tmp_path / "two.step", two_shapes)
    back = read_step_properties(files[0])
    assert back["solids"] == 2 and back["faces"] == props["triangles"]
    assert back["volume_mm3"] == pytest.approx(props["volume_mm3"], rel=1e-3)
    assert back["area_mm2"] == pytest.approx(props["area_mm2"], rel=1e-3)
    side = json.loads(files[-1].read_text())
    assert side["extra"]["step_check"]["solids"] == 2
    cube = _box(10.0, [0, 0, 0])
    export_mesh(tmp_path / "cube.step", cube)
    c = read_step_properties(tmp_path / "cube.step")
    assert c["volume_mm3"] == pytest.approx(1000.0, rel=1e-9)
    assert c["area_mm2"] == pytest.approx(600.0, rel=1e-9)


def test_step_check_names_both_numbers(tmp_path, two_shapes):
    """A STEP file checked against another mesh (scaled by 1.01: volume +3 %, area +2 %):
    the error names the read-back and the mesh figures."""
    write_step(tmp_path / "a.step", two_shapes)
    bigger = Mesh(two_shapes.vertices * 1.01, two_shapes.triangles)
    with pytest.raises(ValueError) as err:
        check_step(tmp_path / "a.step", bigger)
    msg = str(err.value)
    back = read_step_properties(tmp_path / "a.step")
    want = mesh_properties(bigger)
    assert f"{back['volume_mm3']:.6g} mm^3 read back" in msg
    assert f"{want['volume_mm3']:.6g} mm^3 in the mesh" in msg and "0.1%" in msg
    one = _box(10.0, [0, 0, 0])
    with pytest.raises(ValueError, match="2 solids for 1 mesh components"):
        check_step(tmp_path / "a.step", one)


def test_step_refuses_an_open_mesh(tmp_path, two_shapes):
    openm = Mesh(two_shapes.vertices, two_shapes.triangles[1:])
    with pytest.raises(ValueError, match="watertight"):
        export_mesh(tmp_path / "o.step", openm)
    assert not (tmp_path / "o.step").exists()


def test_decimate_components_keeps_small_parts():
    """A 5000-facet sphere and a 12-facet cube decimated to 500: a global budget collapses the
    small part; per component, the cube keeps its 12 triangles (min(F_c, 20)) and stays
    closed, and the total stays near the budget."""
    sphere = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(20.0, 50))
    both = _join(sphere, _box(2.0, [50, 0, 0]))
    out = decimate_components(both, 500)
    props = mesh_properties(out)
    assert props["components"] == 2 and props["watertight"]
    assert len(out.triangles) <= 500 + 12
    assert np.sum(out.vertices[:, 0] > 45) == 8  # the cube's corners, untouched


def _flagged(mesh: Mesh) -> Mesh:
    """Mark the triangles with a centroid below z = 0 as filled (a known, checkable split)."""
    c = mesh.vertices[mesh.triangles].mean(axis=1)
    return Mesh(mesh.vertices, mesh.triangles, mesh.vertex_normals,
                np.full(mesh.vertices.shape, 0.5), np.abs(np.minimum(mesh.vertices[:, 2], 0)),
                mesh.vertices[:, 2] < 0, c[:, 2] < 0)


def test_ply_carries_the_flags_and_distances(tmp_path):
    """PLY: vertex 'filled' and 'distance_mm', face 'filled'; our reader and trimesh's both
    read them back (float32 distances: 1e-6 relative)."""
    import trimesh

    m = _flagged(Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 12)))
    export_mesh(tmp_path / "m.ply", m)
    back = read_ply_mesh(tmp_path / "m.ply")
    np.testing.assert_array_equal(back.vertex_filled, m.vertex_filled)
    np.testing.assert_array_equal(back.triangle_filled, m.triangle_filled)
    np.testing.assert_allclose(back.vertex_distance_mm, m.vertex_distance_mm, rtol=1e-6,
                               atol=1e-6)
    t = trimesh.load(tmp_path / "m.ply", process=False)
    raw = t.metadata["_ply_raw"]
    assert np.array_equal(raw["vertex"]["data"]["filled"].ravel().astype(bool), m.vertex_filled)
    assert len(t.faces) == len(m.triangles)
    # open3d still reads the file (unknown properties ignored)
    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "m.ply")).triangles) == len(m.triangles)


def test_obj_and_glb_put_the_fill_in_its_own_material(tmp_path):
    """OBJ: two groups/materials with the measured and filled triangle counts; GLB: two
    primitives whose index counts are three times those counts, materials named."""
    m = _flagged(Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 12)))
    n_fill = int(m.triangle_filled.sum())
    n_meas = len(m.triangles) - n_fill
    export_mesh(tmp_path / "m.obj", m)
    lines = (tmp_path / "m.obj").read_text().splitlines()
    groups: dict[str, int] = {}
    cur = None
    for ln in lines:
        if ln.startswith("usemtl "):
            cur = ln.split()[1]
        elif ln.startswith("f "):
            groups[cur] = groups.get(cur, 0) + 1
    assert groups == {"fringescan": n_meas, "fringescan_filled": n_fill}
    assert "newmtl fringescan_filled" in (tmp_path / "m.mtl").read_text()
    export_mesh(tmp_path / "m.glb", m)
    data = (tmp_path / "m.glb").read_bytes()
    (jlen,) = struct.unpack("<I", data[12:16])
    gltf = json.loads(data[20:20 + jlen])
    prims = gltf["meshes"][0]["primitives"]
    counts = [gltf["accessors"][p["indices"]]["count"] for p in prims]
    names = [gltf["materials"][p["material"]]["name"] for p in prims]
    assert counts == [3 * n_meas, 3 * n_fill]
    assert names == ["fringescan", "fringescan_filled"]
    import trimesh

    scene = trimesh.load(tmp_path / "m.glb")
    assert sum(len(g.faces) for g in scene.geometry.values()) == len(m.triangles)


def test_object_frame_of_a_turntable_view():
    """An object in its own coordinates (up = -y, as the virtual rig's meshes: the rig's axis
    direction is (0, -1, 0)) seen at 35 degrees on the rig's turntable
    (devices/virtual.py: X_world = R(axis, a) X_obj + c). The object frame recovers its height
    above the base exactly (z = -y_obj - min(-y_obj)) and its distance from the axis (a
    rotation about it is free), to float rounding."""
    from fringescan.devices.virtual import RigConfig, VirtualRig

    rig = VirtualRig("plane", RigConfig(camera_size=(8, 8)))
    rng = np.random.default_rng(0)
    obj = rng.uniform(-40, 40, size=(500, 3))
    T = rig.turntable_pose(35.0)
    cam = obj @ T[:3, :3].T + T[:3, 3]
    F = object_frame(cam, rig.config.turntable_axis_point_mm, rig.config.turntable_axis_direction)
    out = cam @ F[:3, :3].T + F[:3, 3]
    np.testing.assert_allclose(out[:, 2], -obj[:, 1] - np.min(-obj[:, 1]), atol=1e-9)
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.hypot(obj[:, 0], obj[:, 2]),
                               atol=1e-9)
    assert np.linalg.det(F[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-zero direction"):
        object_frame(cam, [0, 0, 0], [0, 0, 0])
    # glTF: the object's +Z becomes +Y (up in every glTF viewer), still a rotation
    g = GLTF_FROM_Z_UP[:3, :3] @ [0, 0, 1.0]
    assert g.tolist() == [0.0, 1.0, 0.0] and np.linalg.det(GLTF_FROM_Z_UP[:3, :3]) == 1.0
    moved = transform_mesh(Mesh(cam[:3], np.array([[0, 1, 2]])), F)
    np.testing.assert_allclose(moved.vertices, out[:3])


# --------------------------------------------------------------------------- a whole session
def _cli(argv):
    import argparse

    from fringescan.app import cli, cli_stitch

    ap = cli.build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    if "stitch" not in sub.choices:  # until app/cli.py registers the commands itself
        cli_stitch.add_commands(sub)
    args = ap.parse_args(argv)
    return args.func(args)


@pytest.mark.slow
def test_session_exports_in_the_object_frame_with_the_fill_reported(tmp_path, capsys):
    """4 views x 90 degrees of the bunny on the virtual rig (demo protocol), meshed at depth 7.

    - mesh.json's watertight agrees with trimesh on mesh.ply; the filled area is reported and
      the PLY export carries the flags;
    - STEP at the stated default resolution: every component a solid, read back within 0.1 %;
    - the object frame: the rig's axis (0, -1, 0) through c becomes +Z through the origin
      (view 0 is at angle 0, so its camera frame is the object's frame shifted by c: the
      calibration's axis is the rig's, exact), the lowest measured point is at z = 0, and the
      true bunny moved by the stated transform lies on the exported mesh (area-sampled median
      within 0.5 mm: the cloud noise ~0.05 mm and a 1.1 * 170 / 128 = 1.5 mm Poisson cell);
    - --frame camera keeps mesh.ply's coordinates; a bad --triangles is one line, exit 2."""
    import trimesh

    from fringescan.app.cli import main
    from fringescan.devices.virtual import RigConfig, load_mesh
    from fringescan.processing.meshing import surface_distance

    s = tmp_path / "s"
    assert main(["scan", str(s), "--views", "4", "--step-deg", "90", "--protocol", "demo",
                 "--quiet"]) == 0
    assert main(["process", str(s), "--quiet"]) == 0
    assert _cli(["stitch", str(s), "--quiet"]) == 0
    assert _cli(["mesh", str(s), "--depth", "7"]) == 0
    out = capsys.readouterr().out
    info = json.loads((s / "model" / "mesh.json").read_text())
    assert f"{info['filled_share']:.1%} of the surface" in out
    assert 0.0 <= info["filled_share"] <= 0.5 and info["units"] == "mm"
    ply = read_ply_mesh(s / "model" / "mesh.ply")
    tm = trimesh.Trimesh(ply.vertices, ply.triangles, process=True)
    assert info["watertight"] == tm.is_watertight
    assert ply.vertex_filled is not None and ply.triangle_filled is not None

    assert _cli(["export", str(s), "--format", "step"]) == 0
    out = capsys.readouterr().out
    side = json.loads((s / "model" / "mesh.step.json").read_text())
    res, chk = side["extra"]["resolution"], side["extra"]["step_check"]
    assert res["triangles_written"] == min(20000, res["triangles_in_mesh"])
    assert chk["solids"] == chk["components"]
    assert chk["volume_mm3"] == pytest.approx(chk["mesh_volume_mm3"], rel=1e-3)
    assert f"{res['triangles_written']} of {res['triangles_in_mesh']} triangles" in out
    assert side["extra"]["units"] == "mm" and side["extra"]["frame"]["name"] == "object"

    assert _cli(["export", str(s), "--format", "ply", "--output", str(tmp_path / "o.ply")]) == 0
    side = json.loads((tmp_path / "o.ply.json").read_text())
    T = np.asarray(side["extra"]["frame"]["transform"])
    cfg = RigConfig()
    c = np.asarray(cfg.turntable_axis_point_mm, float)
    d = np.asarray(cfg.turntable_axis_direction, float)
    # rotation: the axis to +Z (the registration's poses carry it; 0.1 deg)
    assert np.degrees(np.arccos(np.clip((T[:3, :3] @ d)[2], -1, 1))) < 0.1
    assert np.hypot(*(T[:3, :3] @ c + T[:3, 3])[:2]) < 0.1  # the axis through the origin
    exported = read_ply_mesh(tmp_path / "o.ply")
    assert exported.vertices[~exported.vertex_filled, 2].min() == pytest.approx(0.0, abs=1e-4)
    gt = load_mesh("bunny")
    truth = Mesh((np.asarray(gt.vertices) + c) @ T[:3, :3].T + T[:3, 3],
                 np.asarray(gt.triangles))
    measured = Mesh(exported.vertices, exported.triangles[~exported.triangle_filled])
    r = surface_distance(measured, truth, 20000, rng=0)
    assert r["mesh_to_reference"]["p50_mm"] < 0.5
    # the base is the lowest vertex flagged measured, within the measured tolerance of a
    # measured point, so z = 0 lies at most that far below the lowest measured point; the true
    # lowest point may lie lower still where no view saw it (under the bunny), by a few cells
    tol = info["measured_tolerance_mm"]
    assert -3.0 < truth.vertices[:, 2].min() <= tol

    assert _cli(["export", str(s), "--format", "stl", "--frame", "camera",
                 "--output", str(tmp_path / "c.stl")]) == 0
    cam = trimesh.load(tmp_path / "c.stl", process=False)
    np.testing.assert_allclose(np.sort(cam.vertices[:, 1]),
                               np.sort(ply.vertices[ply.triangles].reshape(-1, 3)[:, 1]),
                               atol=1e-3)  # float32 STL
    capsys.readouterr()
    assert _cli(["export", str(s), "--format", "step", "--triangles", "lots"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error: --triangles must be a number") and "full" in err
    assert _cli(["export", str(s), "--format", "stl", "--triangles", "2"]) == 2
    assert "at least 4" in capsys.readouterr().err
    # no axis known (the pass declared without one): the fallback is stated, on stderr too
    man = s / "session.json"
    doc = json.loads(man.read_text())
    doc["passes"] = [{"pass": 0, "axis": None}]
    man.write_text(json.dumps(doc))
    assert _cli(["export", str(s), "--format", "stl", "--output", str(tmp_path / "f.stl")]) == 0
    cap = capsys.readouterr()
    assert "warning: no turntable axis is known" in cap.err
    fr = json.loads((tmp_path / "f.stl.json").read_text())["extra"]["frame"]
    assert fr["description"].startswith("fallback object frame") and fr["units"] == "mm"


def test_nodes_compare_both_ways_and_export_at_a_chosen_resolution(tmp_path, two_shapes):
    """The node declarations register (checked at load), CompareMeshNode reports both
    directions of area-sampled distances (a mesh against itself: 0 to float32 of the ray
    scene, 1e-5 mm), ExportMeshNode writes STEP at the resolution given with both solids."""
    from fringescan.plugins.registry import Registry
    from fringescan.plugins.stitching_nodes import CompareMeshNode, ExportMeshNode

    reg = Registry()
    assert reg.register(CompareMeshNode) and reg.register(ExportMeshNode), reg.errors
    ref = tmp_path / "ref.ply"
    o3d.io.write_triangle_mesh(str(ref), two_shapes.to_open3d())
    rep = CompareMeshNode().run({"mesh": two_shapes}, {**CompareMeshNode.defaults(),
                                                      "reference": str(ref),
                                                      "samples": 2000}, None)["report"]
    assert rep["mesh_to_reference"]["max_mm"] < 1e-4
    assert rep["reference_to_mesh"]["max_mm"] < 1e-4
    pts = tmp_path / "pts.ply"
    o3d.io.write_point_cloud(str(pts), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(two_shapes.vertices)))
    with pytest.raises(ValueError, match="holds no triangles"):
        CompareMeshNode().run({"mesh": two_shapes}, {**CompareMeshNode.defaults(),
                                                    "reference": str(pts)}, None)
    out = ExportMeshNode().run({"mesh": two_shapes}, {**ExportMeshNode.defaults(),
                                                     "path": str(tmp_path / "n.step"),
                                                     "format": "step",
                                                     "triangles": 100}, None)
    back = read_step_properties(out["path"])
    side = json.loads((tmp_path / "n.step.json").read_text())
    assert back["solids"] == 2 and back["faces"] == side["extra"]["resolution"][
        "triangles_written"] <= 100 + 12
