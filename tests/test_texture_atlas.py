"""Texture atlas (UV map + baked image) on a sphere whose colour is a known smooth function of
position; OBJ and GLB read back by trimesh."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from fringescan.processing.export import export_mesh
from fringescan.processing.meshing import Mesh, mesh_properties, texture_atlas

RADIUS = 25.0  # mm
SIZE = 512  # px: a fast atlas; triangles still cover many texels


def _colour(x: np.ndarray) -> np.ndarray:
    """Smooth RGB in [0.1, 0.9]: one period per 2 pi 15 mm = 94 mm, a phase per channel."""
    return 0.5 + 0.4 * np.sin(x / 15.0 + np.array([0.0, 1.0, 2.0]))


@pytest.fixture(scope="module")
def sphere():
    import open3d as o3d

    m = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(RADIUS, 30))
    m.vertex_colors = _colour(m.vertices)
    return m


@pytest.fixture(scope="module")
def atlas(sphere):
    return texture_atlas(sphere, size_px=SIZE)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """What a viewer does: texel (col, row) centre at u = (col + .5) / W, v = 1 - (row + .5) / H."""
    img = image.astype(np.float64) / 255.0
    h, w = img.shape[:2]
    x, y = uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)


def _corner_bound(uvs: np.ndarray, shape: tuple, vertices: np.ndarray,
                  triangles: np.ndarray) -> np.ndarray:
    """Per-vertex bound on |texture(uv) - colour| (colour units).

    The baked field is the piecewise-linear interpolant of the vertex colours
    in texel space, exact at covered texel centres up to uint8 rounding
    (0.5 / 255). Bilinear sampling at a corner mixes 4 texels whose centres lie
    within sqrt(2) px of it; a texel outside the chart (gutter) copies the
    nearest covered texel, at most another sqrt(2) px away (true at chart
    corners no sharper than 45 degrees; the per-triangle cells have exactly
    45 degree tips). So each texel holds the field at most 2 sqrt(2) px from
    the corner, and the error is below 0.5/255 + 2 sqrt(2) * G, G the steepest
    texel-space colour gradient of the triangles around the vertex (computed
    here from the UVs and colours)."""
    h, w = shape[:2]
    p = np.column_stack([uvs[:, 0] * w, (1.0 - uvs[:, 1]) * h])
    c = _colour(vertices)
    f = triangles
    m = np.stack([p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]], axis=1)
    dc = np.stack([c[f[:, 1]] - c[f[:, 0]], c[f[:, 2]] - c[f[:, 0]]], axis=1)
    g = np.linalg.norm(np.linalg.solve(m, dc), axis=1).max(axis=1)  # (F,) per texel
    gv = np.zeros(len(vertices))
    np.maximum.at(gv, f.ravel(), np.repeat(g, 3))
    return 0.5 / 255 + 2 * np.sqrt(2) * gv


def test_atlas_uvs_and_seams(sphere, atlas):
    t = atlas
    assert t.image.shape == (SIZE, SIZE, 3) and t.image.dtype == np.uint8
    assert t.uvs.shape == (len(t.vertices), 2)
    assert t.uvs.min() >= 0.0 and t.uvs.max() <= 1.0
    # seam splits only copy vertices: every source vertex is present, positions identical
    assert len(t.vertices) > len(sphere.vertices)
    assert set(t.source_index.tolist()) == set(range(len(sphere.vertices)))
    np.testing.assert_array_equal(t.vertices, sphere.vertices[t.source_index])
    np.testing.assert_array_equal(t.source_index[t.triangles], sphere.triangles)
    # no triangle degenerates in UV space (the bake and the bound below need its gradient)
    p = t.uvs[t.triangles] * SIZE  # (F, 3, 2) px
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    assert np.all(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0)


def test_texture_reproduces_vertex_colours(atlas):
    """Measured at 512 px (1742 -> ~1866 vertices): worst corner 0.75 of its bound (3.3
    levels), median error 0.34 levels; at 2048 px 0.71 of the bound, 0.8 levels max."""
    t = atlas
    err = np.abs(_bilinear(t.image, t.uvs) - _colour(t.vertices)).max(axis=1)
    bound = _corner_bound(t.uvs, t.image.shape, t.vertices, t.triangles)
    assert np.all(err <= bound), (err / bound).max()


def test_no_black_in_gutter(atlas):
    """Colours are in [0.1, 0.9]; the gutter and the background are filled from the charts, so
    no texel is darker than 0.1 * 255 - 0.5 (uint8 rounding)."""
    assert atlas.image.min() >= np.floor(0.1 * 255 - 0.5)


def test_non_manifold_mesh_gets_per_triangle_charts(sphere):
    """A fin on one edge (three triangles share it) defeats UVAtlas; "auto" then charts every
    triangle alone, and the same corner bound holds (the colour is linear on each triangle,
    so the affine map onto a cell changes nothing but the texel-space gradient G). Measured at
    1024 px: worst corner 0.89 of its bound (1.2 levels), median 0.43 levels."""
    a, b = sphere.triangles[0, :2]
    tip = (sphere.vertices[a] + sphere.vertices[b]) / 2 * 1.2  # sticks out of the surface
    v = np.vstack([sphere.vertices, tip])
    fin = Mesh(v, np.vstack([sphere.triangles, [[a, b, len(v) - 1]]]),
               vertex_colors=_colour(v))
    with pytest.raises(ValueError, match="manifold"):
        texture_atlas(fin, size_px=SIZE, method="uvatlas")
    t = texture_atlas(fin, size_px=1024)
    assert t.method == "per_triangle"
    assert len(t.vertices) == 3 * len(fin.triangles)
    assert t.uvs.min() >= 0.0 and t.uvs.max() <= 1.0
    err = np.abs(_bilinear(t.image, t.uvs) - _colour(t.vertices)).max(axis=1)
    assert np.all(err <= _corner_bound(t.uvs, t.image.shape, t.vertices, t.triangles))
    with pytest.raises(ValueError, match="too small"):
        texture_atlas(fin, size_px=64, method="per_triangle")


def test_uncoloured_mesh_refused(sphere):
    plain = Mesh(sphere.vertices, sphere.triangles)
    with pytest.raises(ValueError, match="vertex colours"):
        texture_atlas(plain)
    with pytest.raises(ValueError, match="OBJ or GLB"):
        export_mesh("unused.stl", sphere, texture=True)


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_textured_export_read_back_by_trimesh(sphere, tmp_path, fmt):
    """trimesh reads UVs and the image; sampling its image at its UVs gives the colours within
    the corner bound (so the v conventions of both writers agree with the bake). Geometry: OBJ
    prints 6 decimals (5e-7 mm rounding); GLB stores float32 metres (2^-24 relative ~ 1.5e-6 mm
    at 25 mm): positions to 1e-5 mm, and area and volume to 1e-5 relative."""
    import cv2
    import trimesh
    from scipy.spatial import cKDTree

    files = export_mesh(tmp_path / f"m.{fmt}", sphere, texture=True, texture_size_px=SIZE)
    names = [f.name for f in files]
    assert names[0] == f"m.{fmt}" and names[-1] == f"m.{fmt}.json"
    if fmt == "obj":
        assert names[1:3] == ["m.mtl", "m.png"]
        assert "map_Kd m.png" in (tmp_path / "m.mtl").read_text()
        assert "\nvt " in (tmp_path / "m.obj").read_text()
    side = json.loads((tmp_path / f"m.{fmt}.json").read_text())
    assert side["extra"]["texture"]["size_px"] == SIZE
    if fmt == "obj":
        assert set(side["companion_files"]) == {"m.mtl", "m.png"}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)  # no temporaries left
    if fmt == "glb":
        raw = (tmp_path / "m.glb").read_bytes()
        (n,) = struct.unpack("<I", raw[12:16])
        doc = json.loads(raw[20:20 + n])
        prim = doc["meshes"][0]["primitives"][0]
        assert "TEXCOORD_0" in prim["attributes"] and "COLOR_0" not in prim["attributes"]
        tex = doc["materials"][prim["material"]]["pbrMetallicRoughness"]["baseColorTexture"]
        assert doc["images"][doc["textures"][tex["index"]]["source"]]["mimeType"] == "image/png"

    back = trimesh.load(tmp_path / f"m.{fmt}", force="mesh", process=False)
    assert isinstance(back.visual, trimesh.visual.TextureVisuals)
    mat = back.visual.material
    img = mat.image if fmt == "obj" else mat.baseColorTexture
    img = np.asarray(img.convert("RGB"))
    assert img.shape == (SIZE, SIZE, 3)

    if fmt == "obj":
        np.testing.assert_array_equal(img, cv2.imread(str(tmp_path / "m.png"))[..., ::-1])
    scale = 1.0 if fmt == "obj" else 1e3  # GLB in metres
    v = np.asarray(back.vertices) * scale
    uv = np.asarray(back.visual.uv)
    f = np.asarray(back.faces)
    assert uv.min() >= 0 and uv.max() <= 1
    # same geometry up to seam splits: every read-back vertex is a source vertex and vice versa
    # (UVAtlas is not bit-reproducible between runs, so the split pattern is not compared)
    d, j = cKDTree(sphere.vertices).query(v)
    assert d.max() < 1e-5 and set(j.tolist()) == set(range(len(sphere.vertices)))
    np.testing.assert_array_equal(np.sort(j[f], axis=1), np.sort(sphere.triangles, axis=1))
    err = np.abs(_bilinear(img, uv) - _colour(v)).max(axis=1)
    # + 1e-4: the bound's colours are taken at the read-back positions (1e-5 mm off)
    assert np.all(err <= _corner_bound(uv, img.shape, v, f) + 1e-4)
    props = mesh_properties(sphere)
    assert back.volume * scale**3 == pytest.approx(props["volume_mm3"], rel=1e-5)
    assert back.area * scale**2 == pytest.approx(props["area_mm2"], rel=1e-5)
