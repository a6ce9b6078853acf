"""Project files of the desktop application: what the window shows, saved so it reopens exactly.

A project is a small versioned JSON document::

    {"format": "fringescan-project", "version": 1,
     "session": "my_session",            # relative to the project file when inside its folder
     "graph": {... the core graph JSON (fringescan-graph) with its "layout" ...},
     "session_settings": {"object": "bunny", "protocol": "demo", "bit_depth": 8, ...},
     "view": {"camera": [[x, y, z], [fx, fy, fz], [ux, uy, uz]], "color_by": "intensity",
              "point_size": 2.0, "tab": 0, "selected_view": 0}}

The session folder itself is never copied: the project points at it. Recent
files are kept in ``QSettings`` (:class:`RecentFiles`); everything else here is
plain Python so the format can be read and tested without Qt.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "PROJECT_FORMAT",
    "PROJECT_VERSION",
    "Project",
    "RecentFiles",
    "load_project",
    "save_project",
]

PROJECT_FORMAT = "fringescan-project"
PROJECT_VERSION = 1


@dataclass
class Project:
    """The state of the window that a project file keeps.

    Attributes
    ----------
    session : str or None
        Session folder (absolute once loaded).
    graph : dict or None
        The processing graph as the core's JSON (``Graph.to_dict()`` plus an
        optional ``"layout"`` of node positions in scene pixels).
    session_settings : dict
        Capture settings of the session panel (object, protocol, bit depth,
        exposure in ms, number of views, step in degrees).
    view : dict
        Viewport and window state (camera position, colour map, point size,
        open tab, selected view).

    Examples
    --------
    >>> p = Project(session="/data/s1", view={"point_size": 3.0})
    >>> Project.from_dict(p.to_dict()) == p
    True
    """

    session: str | None = None
    graph: dict | None = None
    session_settings: dict = field(default_factory=dict)
    view: dict = field(default_factory=dict)

    def to_dict(self, base: str | os.PathLike | None = None) -> dict[str, Any]:
        """The JSON form; the session path is made relative to ``base`` when inside it.

        Examples
        --------
        >>> Project(session="/p/s").to_dict(base="/p")["session"]
        's'
        """
        session = self.session
        if session is not None and base is not None:
            try:
                session = Path(session).resolve().relative_to(Path(base).resolve()).as_posix()
            except ValueError:
                session = os.fspath(Path(session).resolve())
        return {"format": PROJECT_FORMAT, "version": PROJECT_VERSION,
                "session": session, "graph": copy.deepcopy(self.graph),
                "session_settings": copy.deepcopy(self.session_settings),
                "view": copy.deepcopy(self.view)}

    @classmethod
    def from_dict(cls, data: Any, base: str | os.PathLike | None = None) -> Project:
        """Read :meth:`to_dict` output; a relative session is resolved against ``base``.

        Raises
        ------
        ValueError
            Not a fringescan project, a version newer than this code reads, or
            entries of the wrong kind (each named).

        Examples
        --------
        >>> Project.from_dict({"format": "fringescan-project", "version": 9}
        ...                   )  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: project format version 9 is newer than this fringescan reads (1); ...
        """
        if not isinstance(data, dict) or data.get("format") != PROJECT_FORMAT:
            raise ValueError(f"not a {PROJECT_FORMAT} document (missing \"format\": "
                             f"\"{PROJECT_FORMAT}\")")
        version = data.get("version")
        if not isinstance(version, int) or version < 1:
            raise ValueError(f"project format version must be an int >= 1, got {version!r}")
        if version > PROJECT_VERSION:
            raise ValueError(f"project format version {version} is newer than this fringescan "
                             f"reads ({PROJECT_VERSION}); update fringescan to open it")
        session = data.get("session")
        if session is not None:
            if not isinstance(session, str):
                raise ValueError(f"project 'session' must be a path string, got {session!r}")
            if base is not None and not Path(session).is_absolute():
                session = os.fspath(Path(base) / session)
        for key in ("graph",):
            if data.get(key) is not None and not isinstance(data[key], dict):
                raise ValueError(f"project {key!r} must be a JSON object, got {data[key]!r}")
        for key in ("session_settings", "view"):
            if not isinstance(data.get(key, {}), dict):
                raise ValueError(f"project {key!r} must be a JSON object, got {data[key]!r}")
        return cls(session=session, graph=copy.deepcopy(data.get("graph")),
                   session_settings=copy.deepcopy(data.get("session_settings", {})),
                   view=copy.deepcopy(data.get("view", {})))


def save_project(path: str | os.PathLike, project: Project) -> Path:
    """Write ``project`` as JSON atomically (the session path relative to the file's folder).

    Returns
    -------
    pathlib.Path
        The file written.

    Examples
    --------
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> p = save_project(Path(d) / "a.fsproj", Project(session=os.path.join(d, "s")))
    >>> load_project(p).session == os.path.join(d, "s")
    True
    """
    from fringescan.processing.session import atomic_write_text

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(project.to_dict(base=path.parent), indent=1) + "\n")
    return path


def load_project(path: str | os.PathLike) -> Project:
    """Read a project file written by :func:`save_project`.

    Raises
    ------
    ValueError
        The file is not valid JSON or not a project (see :meth:`Project.from_dict`);
        the message names the file.
    FileNotFoundError
        No such file.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    try:
        return Project.from_dict(data, base=path.resolve().parent)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


class RecentFiles:
    """Most recently opened project files, kept in ``QSettings`` (newest first).

    Parameters
    ----------
    settings : PySide6.QtCore.QSettings, optional
        Where to keep the list; default ``QSettings("fringescan", "fringescan")``.
    limit : int
        Most entries kept.
    """

    KEY = "recent_projects"

    def __init__(self, settings: Any = None, limit: int = 10) -> None:
        if settings is None:
            from PySide6.QtCore import QSettings

            settings = QSettings("fringescan", "fringescan")
        self.settings = settings
        self.limit = int(limit)

    def paths(self) -> list[str]:
        """The stored paths that still exist, newest first."""
        value = self.settings.value(self.KEY, [])
        if isinstance(value, str):  # QSettings returns a lone entry as a string
            value = [value]
        return [p for p in (value or []) if isinstance(p, str) and Path(p).exists()]

    def add(self, path: str | os.PathLike) -> None:
        """Put ``path`` first (removing an older entry of it)."""
        p = os.fspath(Path(path).resolve())
        items = [p] + [q for q in self.paths() if q != p]
        self.settings.setValue(self.KEY, items[: self.limit])
        self.settings.sync()
