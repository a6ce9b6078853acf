"""Data files shipped with fringescan: built-in meshes and graph templates.

The files live beside this module (``meshes/``, ``graphs/``) and are found with
:mod:`importlib.resources`, so the helpers work from a source checkout, an
editable install and a wheel alike.
"""

from __future__ import annotations

import pathlib
from importlib import resources

__all__ = ["resource_path", "mesh_path", "graph_path"]


def resource_path(*parts: str) -> pathlib.Path:
    """Filesystem path of a packaged resource.

    Parameters
    ----------
    *parts : str
        Path components below the ``fringescan.resources`` package, e.g.
        ``("meshes", "sphere.ply")``. Absolute components and ``..`` are refused.

    Returns
    -------
    pathlib.Path
        The path (it need not exist; check with ``.exists()``).

    Raises
    ------
    ValueError
        If a component is empty, absolute or contains ``..``.

    Examples
    --------
    >>> resource_path("meshes").name
    'meshes'
    """
    for p in parts:
        pp = pathlib.PurePosixPath(str(p))
        if not str(p) or pp.is_absolute() or ".." in pp.parts:
            raise ValueError(
                f"resource path components must be relative and without '..', got {p!r}")
    root = resources.files(__name__)
    # ``files()`` of a regular (on-disk) package is a pathlib.Path already; the
    # package_data in setup.cfg keeps the files on disk in an installed wheel too.
    return pathlib.Path(str(root.joinpath(*parts)))


def mesh_path(name: str) -> pathlib.Path:
    """Path of a built-in mesh ``meshes/<name>.ply`` (``name`` without suffix).

    Examples
    --------
    >>> mesh_path("sphere").name
    'sphere.ply'
    """
    return resource_path("meshes", f"{name}.ply")


def graph_path(name: str) -> pathlib.Path:
    """Path of a built-in graph template ``graphs/<name>.json`` (``name`` without suffix).

    Examples
    --------
    >>> graph_path("basic").name
    'basic.json'
    """
    return resource_path("graphs", f"{name}.json")
