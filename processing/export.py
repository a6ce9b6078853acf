"""Writers of meshes for other software: STL, PLY, OBJ+MTL, GLB and STEP, each with provenance.

Every ``write_*`` function writes through a temporary file in the target
folder and a rename (:func:`fringescan.processing.session.atomic_write_bytes`):
a read-only, full or missing location fails with an ``OSError`` naming the
path and leaves no partial file. Every export also writes a provenance
sidecar ``<file>.json`` (:func:`write_provenance`). Lengths are mm.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from fringescan.processing.meshing import Mesh, TexturedMesh, mesh_properties, texture_atlas
from fringescan.processing.session import _software_version, atomic_write_bytes

__all__ = ["FORMATS", "export_mesh", "file_sha256", "stl_bytes", "ply_bytes", "glb_bytes",
           "obj_text", "png_bytes", "textured_glb_bytes", "textured_obj_text",
           "write_provenance", "write_step", "read_step_properties", "check_step",
           "read_ply_mesh", "object_frame", "transform_mesh", "GLTF_FROM_Z_UP"]

FORMATS = ("stl", "ply", "obj", "glb", "step")


def _check_target(path: Path) -> None:
    if not path.parent.is_dir():
        raise OSError(f"cannot write {path}: the folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise OSError(f"cannot write {path}: the folder {path.parent} is not writable")


def _normals(mesh: Mesh) -> np.ndarray:
    v, f = mesh.vertices, mesh.triangles
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def stl_bytes(mesh: Mesh) -> bytes:
    """Binary STL of a mesh (float32, facet normals from the winding).

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> len(stl_bytes(Mesh(v, np.array([[0, 1, 2]]))))
    134
    """
    f = mesh.triangles
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"] = _normals(mesh)
    rec["v"] = mesh.vertices[f]
    header = f"fringescan {_software_version()} binary STL, units mm".encode()[:80].ljust(80, b" ")
    return header + struct.pack("<I", len(f)) + rec.tobytes()


def ply_bytes(mesh: Mesh) -> bytes:
    """Binary little-endian PLY of a mesh with normals and 8-bit colours when present.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> ply_bytes(Mesh(v, np.array([[0, 1, 2]]))).startswith(b"ply")
    True
    """
    v = mesh.vertices
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.vertex_normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    flags = mesh.vertex_filled is not None and mesh.vertex_distance_mm is not None
    if flags:
        fields += [("filled", "u1"), ("distance_mm", "<f4")]
    data = np.empty(len(v), dtype=fields)
    for i, k in enumerate("xyz"):
        data[k] = v[:, i]
    if mesh.vertex_normals is not None:
        for i, k in enumerate(("nx", "ny", "nz")):
            data[k] = mesh.vertex_normals[:, i]
    if mesh.vertex_colors is not None:
        c = np.round(np.clip(np.nan_to_num(mesh.vertex_colors, nan=0.5), 0, 1) * 255)
        for i, k in enumerate(("red", "green", "blue")):
            data[k] = c[:, i].astype(np.uint8)
    if flags:
        data["filled"] = mesh.vertex_filled.astype(np.uint8)
        data["distance_mm"] = mesh.vertex_distance_mm
    face_fields = [("n", "u1"), ("i", "<i4", 3)]
    if mesh.triangle_filled is not None:
        face_fields.append(("filled", "u1"))
    faces = np.empty(len(mesh.triangles), dtype=face_fields)
    faces["n"] = 3
    faces["i"] = mesh.triangles
    if mesh.triangle_filled is not None:
        faces["filled"] = mesh.triangle_filled.astype(np.uint8)
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0",
              f"comment fringescan {_software_version()} (units: mm)"]
    if flags or mesh.triangle_filled is not None:
        header.append("comment filled: 1 where no measured point lies within the tolerance "
                      "(invented surface); distance_mm: to the nearest measured point")
    header.append(f"element vertex {len(v)}")
    header += [f"property {names[t]} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    if mesh.triangle_filled is not None:
        header.append("property uchar filled")
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + data.tobytes() + faces.tobytes()


_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "<i2",
              "ushort": "<u2", "int16": "<i2", "uint16": "<u2", "int": "<i4", "uint": "<u4",
              "int32": "<i4", "uint32": "<u4", "float": "<f4", "float32": "<f4",
              "double": "<f8", "float64": "<f8"}


def read_ply_mesh(path: str | os.PathLike) -> Mesh:
    """Read a binary little-endian triangle PLY, keeping fringescan's measured/filled flags.

    Reads what :func:`ply_bytes` writes (positions, normals, colours,
    ``filled`` and ``distance_mm`` per vertex, ``filled`` per face); any other
    PLY is read by Open3D (without flags).

    Raises
    ------
    OSError
        If the file cannot be read as a mesh.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> m = Mesh(v, np.array([[0, 1, 2]]), vertex_filled=[0, 0, 1],
    ...          vertex_distance_mm=[0, 0, 2.5], triangle_filled=[True])
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.ply"
    >>> _ = p.write_bytes(ply_bytes(m))
    >>> back = read_ply_mesh(p)
    >>> back.vertex_filled.tolist(), back.triangle_filled.tolist()
    ([False, False, True], [True])
    """
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    head = raw[:end].decode("ascii", "replace").splitlines() if end > 0 else []
    ours = bool(head) and head[0] == "ply" and "format binary_little_endian 1.0" in head
    elements: list[list] = []
    for line in head:
        w = line.split()
        if not w:
            continue
        if w[0] == "element":
            elements.append([w[1], int(w[2]), []])
        elif w[0] == "property" and elements:
            if w[1] == "list":
                ok = w[2] in ("uchar", "uint8") and w[3] in ("int", "int32", "uint", "uint32")
                ours = ours and ok and elements[-1][0] == "face"
                elements[-1][2].append(("n", "u1"))
                elements[-1][2].append(("i", _PLY_TYPES.get(w[3], "<i4"), 3))
            elif w[1] in _PLY_TYPES:
                elements[-1][2].append((w[2], _PLY_TYPES[w[1]]))
            else:
                ours = False
    names = [e[0] for e in elements]
    if not ours or names[:2] != ["vertex", "face"]:
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(path))
        if len(m.triangles) == 0 and not Path(path).is_file():
            raise OSError(f"cannot read the mesh {path}")
        return Mesh.from_open3d(m)
    off = end + len(b"end_header\n")
    vdt, fdt = np.dtype(elements[0][2]), np.dtype(elements[1][2])
    vert = np.frombuffer(raw, vdt, elements[0][1], off)
    off += vdt.itemsize * elements[0][1]
    face = np.frombuffer(raw, fdt, elements[1][1], off)
    if len(face) and np.any(face["n"] != 3):
        raise OSError(f"{path} has faces that are not triangles")
    f = vdt.names

    def cols(keys: tuple) -> np.ndarray | None:
        return np.column_stack([vert[k] for k in keys]).astype(np.float64) \
            if all(k in f for k in keys) else None

    colours = cols(("red", "green", "blue"))
    return Mesh(cols(("x", "y", "z")), face["i"].astype(np.int64), cols(("nx", "ny", "nz")),
                None if colours is None else colours / 255.0,
                vert["distance_mm"].astype(np.float64) if "distance_mm" in f else None,
                vert["filled"].astype(bool) if "filled" in f else None,
                face["filled"].astype(bool) if "filled" in (fdt.names or ()) else None)


def obj_text(mesh: Mesh, mtl_name: str, material: str = "fringescan") -> str:
    """Wavefront OBJ text referring to the material file ``mtl_name``.

    Vertex colours, where present, follow the coordinates (``v x y z r g b``,
    a common extension read by trimesh, MeshLab and Open3D).

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> obj_text(Mesh(v, np.array([[0, 1, 2]])), "m.mtl").splitlines()[-1]
    'f 1//1 2//2 3//3'
    """
    lines = [f"# fringescan {_software_version()}, units mm", f"mtllib {mtl_name}",
             f"o {material}"]
    v = mesh.vertices
    if mesh.vertex_colors is not None:
        c = np.clip(np.nan_to_num(mesh.vertex_colors, nan=0.5), 0, 1)
        lines += [f"v {a:.6f} {b:.6f} {d:.6f} {r:.4f} {g:.4f} {bl:.4f}"
                  for (a, b, d), (r, g, bl) in zip(v, c, strict=True)]
    else:
        lines += [f"v {a:.6f} {b:.6f} {d:.6f}" for a, b, d in v]
    n = mesh.vertex_normals
    if n is None:
        n = np.zeros_like(v)
        np.add.at(n, mesh.triangles.ravel(), np.repeat(_normals(mesh), 3, axis=0))
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    lines += [f"vn {a:.6f} {b:.6f} {d:.6f}" for a, b, d in n]
    for name, tris in _material_groups(mesh.triangles, mesh.triangle_filled, material):
        lines += [f"g {name}", f"usemtl {name}"]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in tris + 1]
    return "\n".join(lines) + "\n"


FILLED_SUFFIX = "_filled"


def _material_groups(triangles: np.ndarray, filled: np.ndarray | None,
                     material: str) -> list[tuple[str, np.ndarray]]:
    """Triangles by material: measured under ``material``, filled under ``<material>_filled``."""
    if filled is None or not filled.any():
        return [(material, triangles)]
    groups = [(material, triangles[~filled])] if (~filled).any() else []
    return groups + [(material + FILLED_SUFFIX, triangles[filled])]


def _mtl(material: str, filled: bool, texture: str | None = None) -> bytes:
    """The MTL of an OBJ: the measured material and, with ``filled``, a salmon one for the fill."""
    kd = "1 1 1" if texture else "0.8 0.8 0.8"
    out = f"newmtl {material}\nKa 1 1 1\nKd {kd}\nKs 0 0 0\nd 1\n"
    if texture:
        out += f"illum 1\nmap_Kd {texture}\n"
    if filled:
        # invented surface: tinted so it stands out in any viewer that reads the MTL
        out += (f"# surface no view measured (hole fill, Poisson extrapolation)\n"
                f"newmtl {material}{FILLED_SUFFIX}\nKa 1 1 1\nKd 0.95 0.55 0.45\nKs 0 0 0\n"
                "d 1\n")
        if texture:
            out += f"illum 1\nmap_Kd {texture}\n"
    return out.encode()


def glb_bytes(mesh: Mesh) -> bytes:
    """glTF 2.0 binary (GLB): positions, normals, vertex colours and indices.

    The glTF unit is the metre; the positions are scaled by 1e-3 so that viewers
    show the object at its true size.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> glb_bytes(Mesh(v, np.array([[0, 1, 2]])))[:4]
    b'glTF'
    """
    colors = None
    if mesh.vertex_colors is not None:
        colors = np.clip(np.nan_to_num(mesh.vertex_colors, nan=0.5), 0, 1)
    return _glb(mesh.vertices, mesh.triangles, mesh.vertex_normals, colors,
                triangle_filled=mesh.triangle_filled)


def _glb(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None,
         colors: np.ndarray | None, uvs: np.ndarray | None = None,
         png: bytes | None = None, triangle_filled: np.ndarray | None = None) -> bytes:
    pos = (vertices * 1e-3).astype("<f4")
    blobs, views, accessors = [], [], []
    offset = 0

    def view(b: bytes, target: int | None) -> int:
        nonlocal offset
        pad = (-len(b)) % 4
        v = {"buffer": 0, "byteOffset": offset, "byteLength": len(b)}
        if target is not None:
            v["target"] = target
        views.append(v)
        blobs.append(b + b"\0" * pad)
        offset += len(b) + pad
        return len(views) - 1

    def add(arr: np.ndarray, target: int, acc: dict) -> int:
        acc["bufferView"] = view(arr.tobytes(), target)
        accessors.append(acc)
        return len(accessors) - 1

    attrs = {"POSITION": add(pos, 34962, {"componentType": 5126, "count": len(pos),
                                          "type": "VEC3", "min": pos.min(0).tolist(),
                                          "max": pos.max(0).tolist()})}
    if normals is not None:
        attrs["NORMAL"] = add(normals.astype("<f4"), 34962,
                              {"componentType": 5126, "count": len(pos), "type": "VEC3"})
    if colors is not None:
        attrs["COLOR_0"] = add(colors.astype("<f4"), 34962,
                               {"componentType": 5126, "count": len(pos), "type": "VEC3"})
    if uvs is not None:
        # glTF's texture origin is the image's top-left corner: v flips.
        st = np.column_stack([uvs[:, 0], 1.0 - uvs[:, 1]]).astype("<f4")
        attrs["TEXCOORD_0"] = add(st, 34962, {"componentType": 5126, "count": len(pos),
                                              "type": "VEC2"})
    # one primitive per material: measured, then filled (invented) surface
    prims, materials = [], []
    for name, tris in _material_groups(triangles, triangle_filled, "fringescan"):
        idx = tris.astype("<u4").ravel()
        ind = add(idx, 34963, {"componentType": 5125, "count": int(idx.size), "type": "SCALAR"})
        pbr: dict = {"metallicFactor": 0.0, "roughnessFactor": 1.0}
        if png is not None:
            pbr["baseColorTexture"] = {"index": 0, "texCoord": 0}
        if name.endswith(FILLED_SUFFIX):
            pbr["baseColorFactor"] = [1.0, 0.6, 0.5, 1.0]  # tinted: no view measured it
        prims.append({"attributes": attrs, "indices": ind, "mode": 4,
                      "material": len(materials)})
        materials.append({"name": name, "pbrMetallicRoughness": pbr})
    gltf = {"asset": {"version": "2.0", "generator": f"fringescan {_software_version()}"},
            "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": prims}], "materials": materials}
    if png is not None:
        img_view = view(png, None)
        # LINEAR filters, CLAMP_TO_EDGE wrapping
        gltf["samplers"] = [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071,
                             "wrapT": 33071}]
        gltf["textures"] = [{"sampler": 0, "source": 0}]
        gltf["images"] = [{"bufferView": img_view, "mimeType": "image/png"}]
    gltf.update({"buffers": [{"byteLength": offset}], "bufferViews": views,
                 "accessors": accessors})
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    bin_ = b"".join(blobs)
    total = 12 + 8 + len(js) + 8 + len(bin_)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(bin_), b"BIN\0") + bin_)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of an (H, W, 3) uint8 RGB image (lossless).

    Raises
    ------
    ValueError
        If the image is not (H, W, 3) uint8.

    Examples
    --------
    >>> png_bytes(np.zeros((4, 4, 3), np.uint8))[:4]
    b'\\x89PNG'
    """
    import cv2

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"texture must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("OpenCV could not encode the texture as PNG")
    return buf.tobytes()


def textured_glb_bytes(tmesh: TexturedMesh, triangle_filled: np.ndarray | None = None) -> bytes:
    """glTF 2.0 binary of a textured mesh: TEXCOORD_0 and the PNG as baseColorTexture.

    Positions in metres (scaled by 1e-3) as in :func:`glb_bytes`; the image is
    embedded in the binary chunk, sampled LINEAR with CLAMP_TO_EDGE; the
    material is non-metallic and fully rough (the colour is the albedo).

    Examples
    --------
    >>> import open3d as o3d
    >>> from fringescan.processing.meshing import texture_atlas
    >>> s = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 8))
    >>> s.vertex_colors = np.full(s.vertices.shape, 0.5)
    >>> textured_glb_bytes(texture_atlas(s, size_px=32))[:4]
    b'glTF'
    """
    return _glb(tmesh.vertices, tmesh.triangles, tmesh.vertex_normals, None, tmesh.uvs,
                png_bytes(tmesh.image), triangle_filled)


def textured_obj_text(tmesh: TexturedMesh, mtl_name: str, material: str = "fringescan",
                      triangle_filled: np.ndarray | None = None) -> str:
    """Wavefront OBJ text with ``v``, ``vt``, ``vn`` and ``f v/vt/vn`` faces.

    One ``vt`` and one ``vn`` per vertex (the vertices are already split along
    the UV seams), so every face corner uses the same index three times.

    Examples
    --------
    >>> import open3d as o3d
    >>> from fringescan.processing.meshing import texture_atlas
    >>> s = Mesh.from_open3d(o3d.geometry.TriangleMesh.create_sphere(10.0, 8))
    >>> s.vertex_colors = np.full(s.vertices.shape, 0.5)
    >>> t = textured_obj_text(texture_atlas(s, size_px=32), "m.mtl")
    >>> t.splitlines()[-1].count("/")
    6
    """
    lines = [f"# fringescan {_software_version()}, units mm", f"mtllib {mtl_name}",
             f"o {material}"]
    lines += [f"v {a:.6f} {b:.6f} {d:.6f}" for a, b, d in tmesh.vertices]
    lines += [f"vt {a:.7f} {b:.7f}" for a, b in tmesh.uvs]
    lines += [f"vn {a:.6f} {b:.6f} {d:.6f}" for a, b, d in tmesh.vertex_normals]
    for name, tris in _material_groups(tmesh.triangles, triangle_filled, material):
        lines += [f"g {name}", f"usemtl {name}"]
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in tris + 1]
    return "\n".join(lines) + "\n"


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file (reader helper for provenance of raw frames)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_provenance(path: str | os.PathLike, *, graph: Any = None, parameters: Any = None,
                     calibration: Any = None, frame_hashes: Any = None,
                     extra: Any = None, companions: Any = None,
                     sidecar: str | os.PathLike | None = None, name: str | None = None,
                     companion_names: dict | None = None) -> Path:
    """Write the provenance sidecar ``<path>.json`` of an exported file (atomically).

    Parameters
    ----------
    path : path
        The exported file (hashed into the sidecar).
    graph, parameters, calibration, frame_hashes, extra : JSON-serialisable, optional
        The processing graph, the parameters of every step, the calibration
        (e.g. ``Calibration.to_dict()``) and ``{frame: sha256}`` of the raw frames.
    companions : sequence of path, optional
        Files written with it (OBJ's MTL and texture PNG), recorded as
        ``{"companion_files": {name: sha256}}``.
    sidecar, name, companion_names : optional
        Where to write the sidecar (default ``<path>.json``), and the names to
        record when ``path`` and the companions are staged temporaries of a
        :class:`~fringescan.processing.transaction.Transaction`.

    Returns
    -------
    Path
        The sidecar's path.
    """
    path = Path(path)
    names = {Path(k): v for k, v in (companion_names or {}).items()}
    doc = {"format": "fringescan-provenance", "version": 1,
           "software": {"name": "fringescan", "version": _software_version()},
           "file": name or path.name, "sha256": file_sha256(path), "graph": graph,
           "parameters": parameters, "calibration": calibration,
           "raw_frames_sha256": frame_hashes, "extra": extra}
    if companions:
        doc["companion_files"] = {names.get(Path(c), Path(c).name): file_sha256(c)
                                  for c in companions}
    side = Path(sidecar) if sidecar is not None else path.with_name(path.name + ".json")
    atomic_write_bytes(side, json.dumps(doc, indent=1, default=_json_default).encode())
    return side


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def _step_solid(v: np.ndarray, f: np.ndarray) -> Any:
    """One closed component as a B-rep solid: shared vertices and edges, one planar face each.

    The topology is built directly from the mesh's (a vertex per mesh vertex,
    an edge per mesh edge, used forward by one face and reversed by the
    other), so nothing is sewn by tolerance and every face is kept."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import (
        BRepBuilderAPI_MakeEdge,
        BRepBuilderAPI_MakeFace,
        BRepBuilderAPI_MakeVertex,
    )
    from OCP.gp import gp_Dir, gp_Pln, gp_Pnt
    from OCP.TopoDS import TopoDS_Shell, TopoDS_Solid, TopoDS_Wire

    used = np.unique(f)
    verts = {int(i): BRepBuilderAPI_MakeVertex(gp_Pnt(*map(float, v[i]))).Vertex() for i in used}
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel().reshape(3, -1).T
    edges = [BRepBuilderAPI_MakeEdge(verts[int(a)], verts[int(b)]).Edge() for a, b in uniq]
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    builder = BRep_Builder()
    shell = TopoDS_Shell()
    builder.MakeShell(shell)
    for t, (a, b, c) in enumerate(f):
        wire = TopoDS_Wire()
        builder.MakeWire(wire)
        for k, (s0, s1) in enumerate(((a, b), (b, c), (c, a))):
            ed = edges[inv[t, k]]
            builder.Add(wire, ed if s0 < s1 else ed.Reversed())
        plane = gp_Pln(gp_Pnt(*map(float, v[a])), gp_Dir(*map(float, n[t])))
        builder.Add(shell, BRepBuilderAPI_MakeFace(plane, wire).Face())
    shell.Closed(True)
    solid = TopoDS_Solid()
    builder.MakeSolid(solid)
    builder.Add(solid, shell)
    return solid


def _step_shape(mesh: Mesh) -> Any:
    """A compound of one solid per connected component of a watertight mesh."""
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Compound

    from fringescan.processing.meshing import mesh_components

    comp = mesh_components(mesh.triangles, len(mesh.vertices))
    builder = BRep_Builder()
    compound = TopoDS_Compound()
    builder.MakeCompound(compound)
    for c in range(int(comp.max()) + 1):
        builder.Add(compound, _step_solid(mesh.vertices, mesh.triangles[comp == c]))
    return compound


class _QuietOCP:
    """Silence OpenCascade's default messenger (it prints transfer statistics)."""

    def __enter__(self) -> None:
        from OCP.Message import Message, Message_Gravity

        ps = Message.DefaultMessenger_s().Printers()
        self._saved = []
        for i in range(1, ps.Size() + 1):
            p = ps.Value(i)
            self._saved.append((p, p.GetTraceLevel()))
            p.SetTraceLevel(Message_Gravity.Message_Fail)

    def __exit__(self, *exc: object) -> None:
        for p, level in self._saved:
            p.SetTraceLevel(level)


def write_step(path: str | os.PathLike, mesh: Mesh) -> None:
    """Write faceted solids (one planar face per triangle), one per component, as STEP (atomically).

    Parameters
    ----------
    path : path
        Target ``.step`` file.
    mesh : Mesh
        A watertight mesh; every triangle becomes a B-rep face (decimate
        first for a lighter file, :func:`step_triangle_budget`).

    Raises
    ------
    ValueError
        If the mesh is not watertight or has zero-area triangles.
    OSError
        If the target cannot be written.

    Notes
    -----
    Each connected component becomes a closed shell and a solid built
    directly from the mesh topology (``BRep_Builder``: one ``TopoDS_Vertex``
    per vertex, one edge per mesh edge, a planar face per triangle); the
    solids go into one compound, written by ``STEPControl_Writer`` (AP214)
    in millimetres. Use :func:`check_step` to read it back.
    """
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

    path = Path(path)
    _check_target(path)
    if not mesh_properties(mesh)["watertight"]:
        raise ValueError("STEP export needs a watertight mesh (every edge shared by two "
                         "triangles); mesh with fill_holes=True first")
    v, f = mesh.vertices, mesh.triangles
    degenerate = int(np.sum(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]],
                                                    v[f[:, 2]] - v[f[:, 0]]), axis=1) < 1e-12))
    if degenerate:
        raise ValueError(f"the mesh has {degenerate} zero-area triangles, which cannot be STEP "
                         "faces; mesh again (Poisson removes them) or decimate the mesh")
    solid = _step_shape(mesh)
    quiet = _QuietOCP()
    w = STEPControl_Writer()
    Interface_Static.SetCVal_s("write.step.unit", "MM")
    with quiet:
        w.Transfer(solid, STEPControl_AsIs)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with quiet:
            ok = w.Write(tmp) == IFSelect_RetDone
        if not ok:
            raise OSError(f"OpenCascade could not write {path}")
        # One place owns atomic writes (and their file permissions).
        atomic_write_bytes(path, Path(tmp).read_bytes())
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_step_properties(path: str | os.PathLike) -> dict:
    """Read a STEP file back with OpenCascade: volume (mm^3), area (mm^2), solids, faces.

    Raises
    ------
    OSError
        If the file cannot be read as STEP.
    """
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer

    r = STEPControl_Reader()
    with _QuietOCP():
        if r.ReadFile(str(path)) != IFSelect_RetDone:
            raise OSError(f"{path} is not a readable STEP file")
        r.TransferRoots()
    shape = r.OneShape()
    vp, sp = GProp_GProps(), GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, vp)
    BRepGProp.SurfaceProperties_s(shape, sp)

    def count(kind: Any) -> int:
        e, k = TopExp_Explorer(shape, kind), 0
        while e.More():
            k += 1
            e.Next()
        return k

    return {"volume_mm3": float(vp.Mass()), "area_mm2": float(sp.Mass()),
            "solids": count(TopAbs_SOLID), "faces": count(TopAbs_FACE)}


STEP_TOLERANCE = 1e-3  # 0.1 %: a faceted solid read back has the mesh's volume and area exactly


def check_step(path: str | os.PathLike, mesh: Mesh, *, rel: float = STEP_TOLERANCE,
               name: str | None = None) -> dict:
    """Read a written STEP back and compare its volume, area and solids with the mesh.

    Returns
    -------
    dict
        :func:`read_step_properties` plus ``mesh_volume_mm3``, ``mesh_area_mm2``
        and ``components``.

    Raises
    ------
    ValueError
        If a component is missing or the volume or area differs by more than
        ``rel``, naming both numbers.
    """
    back = read_step_properties(path)
    props = mesh_properties(mesh)
    msgs = []
    if back["solids"] != props["components"]:
        msgs.append(f"{back['solids']} solids for {props['components']} mesh components")
    for key, name in (("volume_mm3", "volume"), ("area_mm2", "area")):
        want, got = props[key], back[key]
        if abs(got - want) > rel * abs(want):
            unit = "mm^3" if key == "volume_mm3" else "mm^2"
            msgs.append(f"{name} {got:.6g} {unit} read back, {want:.6g} {unit} in the mesh")
    if msgs:
        raise ValueError(f"the STEP file {name or Path(path).name} does not match the mesh: "
                         f"{'; '.join(msgs)} (tolerance {rel:.1%}); nothing was written")
    return {**back, "mesh_volume_mm3": props["volume_mm3"], "mesh_area_mm2": props["area_mm2"],
            "components": props["components"]}


# glTF's axes are +Y up (glTF 2.0 spec, "Coordinate System and Units"): object +Z -> glTF +Y,
# object +Y -> glTF -Z, so a model in the object frame stands upright in every glTF viewer.
GLTF_FROM_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def object_frame(vertices: np.ndarray, axis_point: Any, axis_direction: Any, *,
                 base_vertices: np.ndarray | None = None) -> np.ndarray:
    """The transform ``(4, 4)`` into the object frame: +Z along the axis, origin on it, base at 0.

    Parameters
    ----------
    vertices : (V, 3) float
        The mesh in its current frame (view 0's camera), mm.
    axis_point, axis_direction : (3,) float
        The turntable axis in that frame (direction: up, towards the top of the object).
    base_vertices : (B, 3) float, optional
        The points that define the base (the measured vertices; default all).

    Returns
    -------
    (4, 4) float64
        ``T`` with ``X_object = T [X, 1]``: rotation taking ``axis_direction``
        to +Z and the old x axis, made perpendicular to it, to +X (the old z
        where x is nearly parallel to the axis); translation putting the axis
        through the origin and the lowest base point at z = 0.

    Raises
    ------
    ValueError
        On a zero or non-finite axis.

    Examples
    --------
    >>> v = np.array([[0.0, 10, 1000], [0, -40, 1000]])  # camera frame, y down
    >>> T = object_frame(v, [0, 0, 1000], [0, -1, 0])
    >>> (v @ T[:3, :3].T + T[:3, 3]).round(6).tolist()
    [[0.0, 0.0, 0.0], [0.0, 0.0, 50.0]]
    """
    d = np.asarray(axis_direction, dtype=np.float64)
    c = np.asarray(axis_point, dtype=np.float64)
    if d.shape != (3,) or c.shape != (3,) or not np.all(np.isfinite(np.r_[d, c])) or \
            np.linalg.norm(d) == 0:
        raise ValueError(f"the axis must be a finite point and a non-zero direction, got "
                         f"{c.tolist()} and {d.tolist()}")
    z = d / np.linalg.norm(d)
    x = np.array([1.0, 0, 0]) - z[0] * z
    if np.linalg.norm(x) < 0.1:  # the old x is (nearly) the axis
        x = np.array([0.0, 0, 1]) - z[2] * z
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    base = np.asarray(vertices if base_vertices is None or not len(base_vertices)
                      else base_vertices, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    T[2, 3] -= float(np.min((base - c) @ z))
    return T


def transform_mesh(mesh: Mesh, T: np.ndarray) -> Mesh:
    """The mesh moved by the rigid transform ``T`` (4, 4): vertices and normals, flags kept.

    Examples
    --------
    >>> T = np.eye(4); T[2, 3] = 5
    >>> transform_mesh(Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]])), T).vertices[0].tolist()
    [0.0, 0.0, 5.0]
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return Mesh(mesh.vertices @ R.T + T[:3, 3], mesh.triangles,
                None if mesh.vertex_normals is None else mesh.vertex_normals @ R.T,
                mesh.vertex_colors, mesh.vertex_distance_mm, mesh.vertex_filled,
                mesh.triangle_filled)


def export_mesh(path: str | os.PathLike, mesh: Mesh, fmt: str | None = None, *,
                provenance: dict | None = None, texture: bool = False,
                texture_size_px: int = 2048, atlas: TexturedMesh | None = None) -> list[Path]:
    """Write ``mesh`` as STL, PLY, OBJ (+MTL), GLB or STEP, plus its provenance sidecar.

    Parameters
    ----------
    path : path
        Target file; its folder must exist and be writable.
    mesh : Mesh
        In mm.
    fmt : {"stl", "ply", "obj", "glb", "step"}, optional
        Default: from the suffix.
    provenance : dict, optional
        Keyword arguments of :func:`write_provenance` (``graph``,
        ``parameters``, ``calibration``, ``frame_hashes``, ``extra``).
    texture : bool
        OBJ and GLB only: bake the vertex colours into a texture atlas
        (:func:`fringescan.processing.meshing.texture_atlas`) and write UVs
        plus the image instead of vertex colours: OBJ gets ``<stem>.png``
        beside it, referenced by ``map_Kd`` in the MTL; GLB embeds the PNG as
        ``baseColorTexture``. Default False: vertex colours as before.
    texture_size_px : int
        Side of the square texture, pixels.
    atlas : TexturedMesh, optional
        With ``texture=True``: the atlas of ``mesh`` already computed
        (:func:`~fringescan.processing.meshing.texture_atlas`), written as it is.

    Returns
    -------
    list of Path
        The files written (the sidecar last).

    Raises
    ------
    ValueError
        On an unknown format or an empty mesh; with ``texture=True``, for a
        format other than OBJ/GLB or a mesh without vertex colours.
    OSError
        If the folder is missing or not writable (nothing is left behind).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> [p.name for p in export_mesh(d / "t.stl", Mesh(v, np.array([[0, 1, 2]])))]
    ['t.stl', 't.stl.json']
    """
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    if fmt == "stp":
        fmt = "step"
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format '{fmt}': use one of {', '.join(FORMATS)}")
    if len(mesh.triangles) == 0:
        raise ValueError("the mesh has no triangles; nothing to export")
    if texture and fmt not in ("obj", "glb"):
        raise ValueError(f"a texture can be exported only to OBJ or GLB, not '{fmt}'; "
                         "use texture=False (PLY keeps the vertex colours)")
    _check_target(path)
    from fringescan.processing.transaction import Transaction

    # The file, its companions and its sidecar appear together or not at all: each is
    # staged under a temporary name and the set is committed by one journal.
    written = [path]
    with Transaction(path.parent) as tx:
        if texture:
            tmesh = atlas if atlas is not None else texture_atlas(mesh, size_px=texture_size_px)
            # the atlas keeps the source's triangles in order, so their flags carry over
            tf = mesh.triangle_filled if mesh.triangle_filled is not None and \
                len(mesh.triangle_filled) == len(tmesh.triangles) else None
            if fmt == "glb":
                atomic_write_bytes(tx.stage(path), textured_glb_bytes(tmesh, tf))
            else:
                mtl, png = path.with_suffix(".mtl"), path.with_suffix(".png")
                atomic_write_bytes(tx.stage(png), png_bytes(tmesh.image))
                atomic_write_bytes(tx.stage(mtl), _mtl("fringescan", tf is not None and
                                                       bool(tf.any()), png.name))
                atomic_write_bytes(tx.stage(path), textured_obj_text(
                    tmesh, mtl.name, triangle_filled=tf).encode())
                written += [mtl, png]
        elif fmt == "stl":
            atomic_write_bytes(tx.stage(path), stl_bytes(mesh))
        elif fmt == "ply":
            atomic_write_bytes(tx.stage(path), ply_bytes(mesh))
        elif fmt == "glb":
            atomic_write_bytes(tx.stage(path), glb_bytes(mesh))
        elif fmt == "obj":
            mtl = path.with_suffix(".mtl")
            tf = mesh.triangle_filled
            atomic_write_bytes(tx.stage(mtl), _mtl("fringescan", tf is not None and bool(tf.any())))
            atomic_write_bytes(tx.stage(path), obj_text(mesh, mtl.name).encode())
            written.append(mtl)
        else:
            tmp_step = tx.stage(path)
            write_step(tmp_step, mesh)
            # read back before the commit: a mismatch aborts the transaction, nothing lands
            step_check = check_step(tmp_step, mesh, name=path.name)
        staged = dict((final, tmp) for tmp, final in tx.parts)
        prov = dict(provenance or {})
        prov.setdefault("companions", written[1:])
        prov["companions"] = [staged.get(Path(c), c) for c in prov["companions"]]
        if fmt == "step":
            extra = prov.get("extra")
            extra = dict(extra) if isinstance(extra, dict) else {"extra": extra} if extra else {}
            prov["extra"] = {**extra, "step_check": step_check}
        if texture:
            extra = prov.get("extra")
            extra = dict(extra) if isinstance(extra, dict) else {"extra": extra} if extra else {}
            prov["extra"] = {**extra,
                             "texture": {"size_px": int(texture_size_px), "gutter_px": 2,
                                         "method": "UVAtlas + barycentric bake"}}
        side = path.with_name(path.name + ".json")
        write_provenance(staged[path], **prov, sidecar=tx.stage(side), name=path.name,
                         companion_names={staged.get(Path(c), Path(c)): Path(c).name
                                          for c in written[1:]})
    written.append(side)
    return written
