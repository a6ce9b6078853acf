"""Meshing and export on a synthetic sphere with an analytic truth; read-back by other libraries."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from fringescan.processing.export import export_mesh, read_step_properties
from fringescan.processing.meshing import (
    Mesh,
    compare_meshes,
    decimate_mesh,
    mesh_properties,
    poisson_mesh,
    sample_surface,
    smooth_mesh,
    stretch_colours,
)

RADIUS = 25.0  # mm


@pytest.fixture(scope="module")
def sphere():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = RADIUS * n + rng.normal(0, 0.02, (len(n), 1)) * n  # 0.02 mm noise along the normal
    mesh, _ = poisson_mesh(pts, n, depth=7)
    return decimate_mesh(smooth_mesh(mesh, 3), 4000)


def test_poisson_sphere_against_analytic(sphere):
    """Depth 7 over 1.1 x 50 mm: 0.43 mm cells; the iso-surface of the interpolated indicator
    lies within a small fraction of a cell, and 4000 triangles of a 25 mm sphere have a sagitta
    of r * (1 - cos(edge / 2r)) ~ 0.02 mm: 0.1 mm RMS bounds both."""
    props = mesh_properties(sphere)
    # area-uniform samples, not vertices: facet interiors count by their area (issue 12)
    r = np.linalg.norm(sample_surface(sphere, 20000, rng=0), axis=1)
    assert props["watertight"]
    assert props["triangles"] <= 4000
    assert np.sqrt(np.mean((r - RADIUS) ** 2)) < 0.1
    # the reverse direction: the true sphere's points to the mesh
    g = np.random.default_rng(1).normal(size=(20000, 3))
    back = compare_meshes(RADIUS * g / np.linalg.norm(g, axis=1, keepdims=True), sphere)
    assert back["rms_mm"] < 0.1
    # volume of the inscribed polyhedron: within 1 % of 4/3 pi r^3 (sagitta/r = 0.1 %, x3)
    assert props["volume_mm3"] == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.01)


def test_compare_meshes_signed_offset(sphere):
    """Points 0.3 mm outside the mesh read +0.3 mm (exact to float32 of the scene, 1e-4 mm)."""
    n = sphere.vertex_normals
    res = compare_meshes(sphere.vertices + 0.3 * n, sphere)
    assert abs(res["p50_mm"] - 0.3) < 0.02  # vertex normals vs face normals on 4000 faces
    assert res["mean_mm"] > 0
    inside = compare_meshes(sphere.vertices - 0.3 * n, sphere)
    assert inside["mean_mm"] < 0


@pytest.mark.parametrize("fmt", ["stl", "ply", "obj", "glb"])
def test_export_read_back_with_trimesh(tmp_path, sphere, fmt):
    """Same vertex count (PLY/OBJ/GLB keep the indexed vertices; STL is merged by trimesh),
    volume and area within float32 rounding (relative 1e-6 per coordinate, x3 for volume)."""
    import trimesh

    colored = Mesh(sphere.vertices, sphere.triangles, sphere.vertex_normals,
                   np.full(sphere.vertices.shape, 0.5))
    files = export_mesh(tmp_path / f"bunny.{fmt}", colored,
                        provenance={"parameters": {"depth": 7}, "frame_hashes": {"f0": "ab"}})
    side = json.loads(files[-1].read_text())
    assert side["parameters"] == {"depth": 7} and side["raw_frames_sha256"] == {"f0": "ab"}
    assert side["software"]["name"] == "fringescan"
    m = trimesh.load(files[0], force="mesh", process=fmt == "stl")
    scale = 1e3 if fmt == "glb" else 1.0  # glTF is in metres
    props = mesh_properties(sphere)
    assert len(m.vertices) == props["vertices"]
    assert m.volume * scale**3 == pytest.approx(props["volume_mm3"], rel=1e-5)
    assert m.area * scale**2 == pytest.approx(props["area_mm2"], rel=1e-5)


def test_export_step_read_back_with_opencascade(tmp_path, sphere):
    """The faceted solid read back by OCP: volume and area within 0.1 % (issue 4)."""
    small = decimate_mesh(sphere, 600)
    props = mesh_properties(small)
    export_mesh(tmp_path / "s.step", small)
    back = read_step_properties(tmp_path / "s.step")
    assert back["solids"] == 1
    assert back["faces"] == props["triangles"]
    assert back["volume_mm3"] == pytest.approx(props["volume_mm3"], rel=1e-3)
    assert back["area_mm2"] == pytest.approx(props["area_mm2"], rel=1e-3)


def test_export_to_missing_or_read_only_folder_leaves_nothing(tmp_path, sphere):
    with pytest.raises(OSError, match="does not exist"):
        export_mesh(tmp_path / "missing" / "m.stl", sphere)
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: a read-only folder is still writable")
        with pytest.raises(OSError, match="not writable"):
            export_mesh(ro / "m.stl", sphere)
        assert list(ro.iterdir()) == []
    finally:
        os.chmod(ro, 0o700)


def test_export_bad_format(tmp_path, sphere):
    with pytest.raises(ValueError, match="unknown export format"):
        export_mesh(tmp_path / "m.xyz", sphere)


@pytest.mark.parametrize("fmt", ["stl", "step"])
def test_failed_write_leaves_no_partial_file(tmp_path, sphere, monkeypatch, fmt):
    """A disk that fills up during the write (the final rename fails): no file, no temporary."""
    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError, match="No space left"):
        export_mesh(tmp_path / f"m.{fmt}", decimate_mesh(sphere, 200))
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- command line
def _cli(argv):
    import argparse

    from fringescan.app import cli, cli_stitch

    ap = cli.build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    if "stitch" not in sub.choices:  # until app/cli.py registers the commands itself
        cli_stitch.add_commands(sub)
    args = ap.parse_args(argv)
    return args.func(args)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert _cli(["stitch", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fringescan: error:") and "Traceback" not in err
    assert _cli(["export", str(tmp_path / "none"), "--format", "stl"]) == 2


def test_cli_help_gives_units(capsys):
    for cmd in ("stitch", "mesh", "export"):
        with pytest.raises(SystemExit):
            _cli([cmd, "--help"])
        out = capsys.readouterr().out
        assert "mm" in out


@pytest.mark.slow
def test_cli_scan_process_stitch_mesh_export(tmp_path, capsys):
    """4 views x 90 degrees on the virtual rig, through to STL, STEP and a textured GLB; missing
    results and a missing output folder fail with exit status 2 and leave nothing behind."""
    from fringescan.app.cli import main
    from fringescan.processing.session import Session

    s = tmp_path / "s"
    assert main(["scan", str(s), "--views", "4", "--step-deg", "90", "--protocol", "demo",
                 "--quiet"]) == 0
    assert _cli(["stitch", str(s), "--quiet"]) == 2  # not processed yet
    assert "fringescan process" in capsys.readouterr().err
    assert main(["process", str(s), "--quiet"]) == 0
    assert _cli(["stitch", str(s), "--quiet"]) == 0
    reg = json.loads((s / "model" / "registration.json").read_text())
    assert all(d["merged"] for d in reg["diagnostics"])
    assert _cli(["mesh", str(s), "--depth", "7", "--raw-colours"]) == 0
    assert json.loads((s / "model" / "mesh.json").read_text())["colour_gain"] == 1.0
    capsys.readouterr()
    assert _cli(["mesh", str(s), "--depth", "7"]) == 0
    # The rig's brightest background is white_level * albedo * (1/2 + ambient) = 0.8 * 0.8 *
    # 0.52 = 0.333 of full scale (a frontal surface), so the gain to 0.95 is at least 2.85.
    info = json.loads((s / "model" / "mesh.json").read_text())
    # 0.05 of gain is 0.006 of full scale on the 99th percentile: 3 sigma of one pixel's
    # background (6660 e: shot noise 82 e per frame, 41 e over the 4 steps = 0.002 of the
    # 20000 e full well), before the blend averages neighbouring points and views.
    assert info["colour_gain"] >= 0.95 / 0.333 - 0.05
    assert f"colour gain {info['colour_gain']:.2f}" in capsys.readouterr().out
    capsys.readouterr()
    for fmt in ("stl", "step"):
        assert _cli(["export", str(s), "--format", fmt]) == 0
    side = json.loads((s / "model" / "mesh.step.json").read_text())
    n_frames = sum(len(v.get("frames", [])) for v in Session.open(s).views)
    assert n_frames == 4 * 14 and len(side["raw_frames_sha256"]) == n_frames  # every raw frame
    assert capsys.readouterr().out.count(f"(mm; {n_frames} frame hashes)") == 2
    assert _cli(["export", str(s), "--format", "glb", "--texture-size", "256"]) == 0
    glb_side = json.loads((s / "model" / "mesh.glb.json").read_text())
    assert glb_side["extra"]["texture"]["size_px"] == 256
    assert glb_side["raw_frames_sha256"] == side["raw_frames_sha256"]
    assert _cli(["export", str(s), "--format", "stl", "--texture-size", "256"]) == 2
    # the viewing copy the window shows: decimated to its budget, UV-mapped, its atlas beside it
    from fringescan.processing.model import model_paths, texture_session

    files = texture_session(s, triangles=3000, texture_size_px=256)
    obj = model_paths(s)["textured"]
    assert files[0] == obj and obj.with_suffix(".png").is_file()
    lines = obj.read_text().splitlines()
    n_faces = sum(ln.startswith("f ") for ln in lines)
    assert 0 < n_faces <= 3000 and any(ln.startswith("vt ") for ln in lines)
    # the arrays the viewport loads are those of the OBJ (one UV per vertex, same triangles)
    with np.load(obj.with_suffix(".npz")) as d:
        tri, uv = d["triangles"], d["uvs"]
    assert len(tri) == n_faces and len(uv) == sum(ln.startswith("vt ") for ln in lines)
    first = next(ln for ln in lines if ln.startswith("f "))
    assert [int(c.split("/")[0]) - 1 for c in first.split()[1:]] == tri[0].tolist()
    back = read_step_properties(s / "model" / "mesh.step")
    assert back["solids"] == 1
    assert _cli(["export", str(s), "--format", "stl", "--output",
                 str(tmp_path / "missing" / "m.stl")]) == 2
    assert not (tmp_path / "missing").exists()


def test_blend_vertex_colors_prefers_frontal_interior_views():
    """Two views of one plane patch: A head-on, grey 0.2; B at 60 deg, grey 0.8.

    At a vertex inside both, the weights are cos(0) : cos(60) = 2 : 1, so the
    blend is (2 * 0.2 + 0.8) / 3 = 0.4 (within 0.01: the cosine of the nearest
    point's ray, not the vertex's, and the pixel-scale edge measure)."""
    from fringescan.processing.meshing import blend_vertex_colors
    from fringescan.processing.registration import ViewCloud, axis_rotation

    x, y = np.meshgrid(np.arange(-30, 30.5, 0.5), np.arange(-30, 30.5, 0.5))
    plane = np.stack([x.ravel(), y.ravel(), np.full(x.size, 500.0)], 1)  # object frame
    normal = np.tile([0, 0, -1.0], (len(plane), 1))
    a = ViewCloud(plane, normal, np.full(plane.shape, 0.2), name="A")
    # view B: its camera sits 60 deg round the patch's centre; express the patch in B's frame
    R = axis_rotation([0, 1, 0], 60)
    c = np.array([0, 0, 500.0])
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = c - R.T @ c  # B -> object
    inv = np.linalg.inv(T)
    b = ViewCloud(plane @ inv[:3, :3].T + inv[:3, 3], normal @ inv[:3, :3].T,
                  np.full(plane.shape, 0.8), name="B")
    out = blend_vertex_colors(np.array([[0.0, 0.0, 500.0]]), [a, b], np.stack([np.eye(4), T]))
    assert out[0, 0] == pytest.approx(0.4, abs=0.01)


def test_stretch_colours_is_one_gain_to_the_chosen_white():
    """Grey levels 0.05..0.35 (a scan's fringe background) and a few unseen rows: the 99th
    percentile becomes exactly the white asked for, every ratio between two seen vertices
    below it is kept (one linear gain), only the top 1 % clip, NaN rows stay NaN."""
    rng = np.random.default_rng(3)
    g = rng.uniform(0.05, 0.35, 10_000)
    c = np.column_stack([g, 0.9 * g, 0.8 * g])
    c[:25] = np.nan
    out, gain = stretch_colours(c, white=0.95)
    seen = np.all(np.isfinite(c), axis=1)
    top = np.quantile(c[seen].max(axis=1), 0.99)
    assert gain == pytest.approx(0.95 / top, rel=1e-12)
    assert np.quantile(out[seen].max(axis=1), 0.99) == pytest.approx(0.95, rel=1e-12)
    below = seen & (c.max(axis=1) * gain <= 1.0)
    np.testing.assert_allclose(out[below], c[below] * gain, rtol=1e-12)
    assert np.all(out[seen] <= 1.0) and (~below[seen]).mean() <= 0.01
    assert np.all(np.isnan(out[~seen]))
    # a bright model keeps its colours; nothing seen, gain 1; bad arguments refused
    assert stretch_colours(np.full((4, 3), 0.99))[1] == 1.0
    assert stretch_colours(np.full((4, 3), np.nan))[1] == 1.0
    with pytest.raises(ValueError, match="white"):
        stretch_colours(c, white=1.5)
