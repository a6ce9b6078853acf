"""Generate the built-in meshes of the virtual rig into ``resources/meshes/``.

Run from the repository root: ``python scripts/make_meshes.py``. The files are
binary PLY, millimetres, in each object's *local frame*: x right, y down, z
away from the camera (the camera frame at turntable angle 0), origin on the
turntable axis, the object centred vertically on the origin (its base at
``y = +height/2``) so that placed at the axis point it is centred in view.

- ``plane``: 400 x 400 mm square at z = 0, normal towards the camera (-z).
- ``sphere``: diameter 100 mm, icosphere of 20480 triangles, centred.
- ``cylinder``: the thesis's 254 mm (10 in) calibrated cylinder, 300 mm tall,
  axis along y, 2048 segments (faceting sagitta r (1 - cos(pi/n)) = 0.15 um),
  closed by two fan caps (watertight).
- ``step_gauge``: 300 x 200 x 20 mm base plate whose front face is z = 0, with
  four 60 mm wide steps of 5, 10, 20, 40 mm towards the camera (the leftmost
  60 mm stay at base level).
- ``dome``: the 400 x 400 mm plane with a spherical cap towards the camera
  (sphere radius 100 mm, centre 80 mm behind the plane: 20 mm high, 120 mm
  across, meeting the plane at 37 degrees), a 2.5 mm height-field grid (chord
  sagitta 2.5^2 / (8 R) = 0.008 mm); the object of the reference-plane tests.
- ``bunny``: the Stanford bunny (``bun_zipper_res2.ply``, see ATTRIBUTION.txt),
  metres -> mm, scaled by 1.5 (~233 mm wide), turned from its y-up frame into
  the y-down frame by a 180 degree rotation about x (so it faces the camera),
  centred on the axis in x and z and vertically on the origin.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
OUT = REPO / "resources" / "meshes"
BUNNY = pathlib.Path("/work/shared/data/stanford_bunny/reconstruction/bun_zipper_res2.ply")

CYLINDER_RADIUS_MM = 127.0
CYLINDER_HEIGHT_MM = 300.0
CYLINDER_SEGMENTS = 2048
SPHERE_RADIUS_MM = 50.0
SPHERE_SUBDIVISIONS = 5
BUNNY_SCALE = 1000.0 * 1.5


def _mesh(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)),
    )
    return m


def plane() -> tuple[np.ndarray, np.ndarray]:
    """400 x 400 mm square at z = 0 facing -z."""
    h = 200.0
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=np.float64)
    # (v0, v2, v1) winding gives the normal (v2 - v0) x (v1 - v0) along -z.
    f = np.array([[0, 2, 1], [0, 3, 2]])
    return v, f


def sphere() -> tuple[np.ndarray, np.ndarray]:
    """Icosphere: an icosahedron subdivided 5 times, vertices pushed onto the sphere."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0)
    m = m.subdivide_midpoint(number_of_iterations=SPHERE_SUBDIVISIONS)
    m.remove_duplicated_vertices()
    v = np.asarray(m.vertices)
    v = SPHERE_RADIUS_MM * v / np.linalg.norm(v, axis=1, keepdims=True)
    return v, np.asarray(m.triangles)


def cylinder() -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder about the y axis, y in [-150, 150], outward normals."""
    n = CYLINDER_SEGMENTS
    phi = 2 * np.pi * np.arange(n) / n
    x, z = CYLINDER_RADIUS_MM * np.cos(phi), CYLINDER_RADIUS_MM * np.sin(phi)
    h = CYLINDER_HEIGHT_MM / 2
    top = np.stack([x, np.full(n, -h), z], axis=1)  # y = -h is the top (y down)
    bottom = np.stack([x, np.full(n, h), z], axis=1)
    v = np.concatenate([top, bottom, [[0, -h, 0], [0, h, 0]]])
    i = np.arange(n)
    j = (i + 1) % n
    ct, cb = 2 * n, 2 * n + 1
    side = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    cap_top = np.stack([np.full(n, ct), j, i], 1)
    cap_bottom = np.stack([np.full(n, cb), n + i, n + j], 1)
    f = np.concatenate([side, cap_top, cap_bottom])
    # Orient every face outwards (the winding above is checked, not assumed).
    c = v[f].mean(axis=1)
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    outward = np.where(np.abs(c[:, 1]) < h - 1e-9, 1, 0)[:, None] * c * [1, 0, 1]
    outward = outward + (np.abs(c[:, 1]) >= h - 1e-9)[:, None] * [0, 1, 0] * np.sign(c[:, 1:2])
    flip = np.einsum("ij,ij->i", nrm, outward) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return v, f


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box with outward normals, 8 vertices, 12 triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)])
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    f = []
    centre = (lo + hi) / 2
    for q in quads:
        for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3])):
            a, b, c = corners[list(tri)]
            if np.dot(np.cross(b - a, c - a), (a + b + c) / 3 - centre) < 0:
                tri = (tri[0], tri[2], tri[1])
            f.append(tri)
    return corners, np.array(f)


def step_gauge() -> tuple[np.ndarray, np.ndarray]:
    """Base plate 300 x 200 x 20 mm (front face z = 0) with steps 5/10/20/40 mm."""
    boxes = [((-150, -100, 0), (150, 100, 20))]
    for k, height in enumerate((5.0, 10.0, 20.0, 40.0)):
        x0 = -90.0 + 60.0 * k
        boxes.append(((x0, -100, -height), (x0 + 60.0, 100, 0)))
    vs, fs, off = [], [], 0
    for lo, hi in boxes:
        v, f = _box(lo, hi)
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def bunny(src: pathlib.Path = BUNNY) -> tuple[np.ndarray, np.ndarray]:
    """The Stanford bunny in the object frame (see the module docstring)."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(src))
    v = np.asarray(m.vertices) * BUNNY_SCALE
    v = v * [1.0, -1.0, -1.0]  # 180 degrees about x: y up -> y down, facing -z
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = v - (lo + hi) / 2  # centred in x, z on the axis and vertically on the origin
    return v, np.asarray(m.triangles)


def dome(step: float = 2.5, radius: float = 100.0, depth: float = 80.0,
         half: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """The plane with a spherical cap of height ``radius - depth`` towards -z."""
    n = int(round(2 * half / step)) + 1
    x = np.linspace(-half, half, n)
    X, Y = np.meshgrid(x, x)
    r2 = X**2 + Y**2
    Z = np.where(r2 < radius**2 - depth**2,
                 -(np.sqrt(np.maximum(radius**2 - r2, 0.0)) - depth), 0.0)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    # the plane's winding: normals towards -z (the camera)
    f = np.concatenate([np.stack([a, c, b], axis=1), np.stack([a, d, c], axis=1)])
    return v, f


BUILDERS = {
    "plane": plane,
    "sphere": sphere,
    "cylinder": cylinder,
    "step_gauge": step_gauge,
    "dome": dome,
    "bunny": bunny,
}


def main(argv: list[str] | None = None) -> int:
    import open3d as o3d

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("names", nargs="*", default=list(BUILDERS))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.names:
        v, f = BUILDERS[name]()
        m = _mesh(v, f)
        path = args.out / f"{name}.ply"
        ok = o3d.io.write_triangle_mesh(str(path), m, write_ascii=False, compressed=False,
                                        write_vertex_normals=False, write_vertex_colors=False)
        if not ok:
            raise RuntimeError(f"could not write {path}")
        print(f"{path.name}: {len(v)} vertices, {len(f)} triangles, {path.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
