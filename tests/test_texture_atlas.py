"""Texture atlas (UV map + baked image) on a sphere whose colour is a known smooth function of
position; OBJ and GLB read back by trimesh."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from fringescan.processing.export import export_mesh
from fringescan.processing.meshing import (
    Mesh,
    _closest_barycentric,
    mesh_properties,
    texture_atlas,
)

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

    Each texel holds the piecewise-linear interpolant of the vertex colours at
    some point ``x`` of the chart, up to uint8 rounding (0.5 / 255): a covered
    texel at its centre, or at the nearest point of its triangle when the
    centre lies just outside it (within rho = sqrt(2)/2 px, half a texel's
    diagonal); a gutter texel copies the nearest covered texel. Bilinear
    sampling at a corner ``c`` mixes 4 texels whose centres ``q`` lie within
    sqrt(2) px of it. The texel holding ``c`` (its vertex pixel, which the
    rasteriser always covers) is within rho of ``c``, so a gutter ``q``'s
    nearest covered texel is within sqrt(2) + rho of ``q`` and holds a point
    within rho of itself: ``|x - c| <= sqrt(2) + (sqrt(2) + rho) + rho
    = 3 sqrt(2)`` px, with no assumption on the chart's corner angles. The
    error is then below 0.5/255 + 3 sqrt(2) * G, G the steepest texel-space
    colour gradient of the triangles within two rings of the vertex (a path
    of 4.2 px from ``c`` can leave its own triangles where they are small),
    computed here from the UVs and colours."""
    h, w = shape[:2]
    p = np.column_stack([uvs[:, 0] * w, (1.0 - uvs[:, 1]) * h])
    c = _colour(vertices)
    f = triangles
    m = np.stack([p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]], axis=1)
    dc = np.stack([c[f[:, 1]] - c[f[:, 0]], c[f[:, 2]] - c[f[:, 0]]], axis=1)
    g = np.linalg.norm(np.linalg.solve(m, dc), axis=1).max(axis=1)  # (F,) per texel
    for _ in range(2):  # one ring, then two: vertex <- its triangles <- their vertices
        gv = np.zeros(len(vertices))
        np.maximum.at(gv, f.ravel(), np.repeat(g, 3))
        g = gv[f].max(axis=1)
    return 0.5 / 255 + 3 * np.sqrt(2) * gv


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
    """Measured over 5 atlases at 512 px (1742 -> ~1866 vertices): worst corner 0.22 of its
    bound (1.3 levels), median error 0.33 levels; at 2048 px 0.50 of the bound, 0.6 levels max.
    (Before texels were evaluated at their triangle's nearest point: 0.75-0.84 of a 2 sqrt(2)
    bound, 3.9 levels at the poles, and one CI run over it.)"""
    t = atlas
    err = np.abs(_bilinear(t.image, t.uvs) - _colour(t.vertices)).max(axis=1)
    bound = _corner_bound(t.uvs, t.image.shape, t.vertices, t.triangles)
    print(f"\natlas {SIZE} px: worst corner {(err / bound).max():.2f} of its bound, max "
          f"{255 * err.max():.2f} levels, median {255 * np.median(err):.2f} levels")
    assert np.all(err <= bound), (err / bound).max()



def test_texels_at_a_fan_of_slivers_hold_the_interpolated_colour(sphere, atlas):
    """Each texel centre near a pole (60 slivers of 6 degrees meet there) against the
    interpolant of the triangle that contains it. A texel the rasteriser gave to a neighbour
    holds the neighbour's nearest point, within rho = sqrt(2)/2 px, so the error is below
    0.5/255 + rho * G, G the star's steepest texel-space gradient. (Clipped barycentrics
    put these texels up to 5 levels off, against a bound of about 1.5 levels.)"""
    t = atlas
    size = t.image.shape[0]
    p = np.column_stack([t.uvs[:, 0] * size - 0.5, (1.0 - t.uvs[:, 1]) * size - 0.5])
    c = _colour(t.vertices)
    checked = 0
    for pole in np.nonzero(np.isin(t.source_index, [0, 1]))[0]:
        star = t.triangles[(t.triangles == pole).any(axis=1)]
        a, b, cc = p[star[:, 0]], p[star[:, 1]], p[star[:, 2]]
        m = np.stack([b - a, cc - a], axis=2)  # (S, 2, 2) columns e1, e2
        dc = np.stack([c[star[:, 1]] - c[star[:, 0]], c[star[:, 2]] - c[star[:, 0]]], axis=1)
        g = np.linalg.norm(np.linalg.solve(np.transpose(m, (0, 2, 1)), dc), axis=1).max()
        cols, rows = np.meshgrid(np.arange(-3, 4) + round(p[pole, 0]),
                                 np.arange(-3, 4) + round(p[pole, 1]))
        for q in np.column_stack([cols.ravel(), rows.ravel()]).astype(float):
            lam12 = np.linalg.solve(m, (q - a)[:, :, None])[:, :, 0]
            lam = np.column_stack([1 - lam12.sum(axis=1), lam12])
            inside = np.nonzero(lam.min(axis=1) >= 0)[0]
            if len(inside) == 0:
                continue  # outside the fan (the pole lies on a chart's border)
            k = inside[0]
            want = lam[k] @ c[star[k]]
            got = t.image[int(q[1]), int(q[0])] / 255.0
            assert np.abs(got - want).max() <= 0.5 / 255 + np.sqrt(0.5) * g + 1e-9, (q, g)
            checked += 1
    assert checked >= 20  # each pole is surrounded by about 49 texels of its own fan


def test_closest_barycentric_is_the_nearest_point_of_the_triangle():
    """Against brute force: the nearest of 20k points spread over each triangle (the grid of
    barycentric steps 1/199 is 0.5 % of the edge, so brute force is worse by at most that)."""
    rng = np.random.default_rng(5)
    i, j = np.meshgrid(np.arange(200), np.arange(200))
    keep = i + j <= 199
    grid = np.column_stack([199 - i[keep] - j[keep], i[keep], j[keep]]) / 199.0
    for thin in (1.0, 0.02, 0.0):  # ordinary, sliver and degenerate (zero-area) triangles
        tri = rng.normal(0, 5, (40, 3, 2))
        tri[:, 2] = tri[:, 0] + thin * (tri[:, 2] - tri[:, 0])
        q = rng.normal(0, 8, (40, 2))
        lam = _closest_barycentric(q, tri[:, 0], tri[:, 1], tri[:, 2])
        assert np.all(lam >= 0) and np.allclose(lam.sum(axis=1), 1)
        x = np.einsum("nk,nkd->nd", lam, tri)
        for n in range(40):
            pts = grid @ tri[n]
            brute = np.linalg.norm(pts - q[n], axis=1).min()
            edge = np.linalg.norm(tri[n] - np.roll(tri[n], 1, axis=0), axis=1).max()
            assert brute - 0.005 * edge <= np.linalg.norm(x[n] - q[n]) <= brute + 1e-12
        inside = lam.min(axis=1) > 0  # a point inside keeps its own coordinates
        assert np.allclose(x[inside], q[inside])


def test_rasteriser_covers_what_the_bound_assumes():
    """The two facts of cv2.fillConvexPoly (LINE_8, 1/256 px) that _corner_bound relies on,
    over 4000 random triangles, a fifth of them slivers: every vertex has a covered texel
    centre within rho = sqrt(2)/2 px, and every covered centre lies within rho of the
    triangle."""
    import cv2

    rng = np.random.default_rng(7)
    rho = np.sqrt(0.5) + 1e-9
    for n in range(4000):
        a = rng.uniform(10, 20, 2)
        tri = np.array([a, a + rng.normal(0, 3, 2), a + rng.normal(0, 3, 2)])
        if n % 5 == 0:
            tri[2] = tri[0] + 0.01 * (tri[2] - tri[0])
        ids = np.zeros((32, 32), np.uint8)
        cv2.fillConvexPoly(ids, np.round(tri * 256).astype(np.int32), 1, lineType=cv2.LINE_8,
                           shift=8)
        rows, cols = np.nonzero(ids)
        q = np.column_stack([cols, rows]).astype(float)
        near = np.linalg.norm(q[None] - tri[:, None], axis=2).min(axis=1)
        assert np.all(near <= rho), (tri, near)
        lam = _closest_barycentric(q, *(np.repeat(tri[k][None], len(q), axis=0)
                                        for k in range(3)))
        assert np.all(np.linalg.norm(lam @ tri - q, axis=1) <= rho), tri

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
