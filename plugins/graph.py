"""A headless processing graph: typed nodes, validated links, versioned files, cached runs.

A *node type* is a :class:`Node` subclass that declares its typed input and
output :class:`Port`\\ s and its :class:`Param`\\ s as data; its ``run`` is a thin
adapter around one function of :mod:`fringescan.processing` (or one device or
session method). A :class:`Graph` holds node instances (a type plus parameter
values) and links ``"node.port" -> "node.port"``; it validates, saves to and
loads from versioned JSON, and executes in topological order with progress,
cancellation and an optional :class:`ResultCache`.

Port types
----------
A link is valid only when the output type equals the input type or one side is
``"any"``. The vocabulary (values are what a port carries):

``frames``
    dict of one view's captures: ``stacks`` {(axis, period_px): (n, H, W)},
    ``shifts`` {(axis, period_px): (n,) rad}, ``white``/``black`` (H, W) or
    None, ``gray`` (n_bits, H, W) or None, ``angle_deg``, ``view`` and
    ``content_hash`` (str: hash of the files read, see :func:`content_hash`).
``image``
    (H, W) float64 intensity.
``phase_set``
    dict: ``wrapped`` list of (H, W) wrapped phases ordered coarse -> fine, rad;
    ``periods_px`` list of float (same order); ``axis`` str; ``modulation``
    (H, W) of the finest period; ``background`` (H, W); ``valid`` (H, W) bool.
``phase``
    (H, W) float64 phase, rad (wrapped or unwrapped; NaN where invalid).
``modulation``
    (H, W) float64 fringe modulation ``b`` (camera counts).
``mask``
    (H, W) bool, True where valid.
``absolute_phase``
    dict: ``phase`` (H, W) rad, ``period_px`` float, ``axis`` str.
``projector_coord``
    dict: ``coord`` (H, W) projector pixel coordinate (column for axis "x",
    row for "y"), NaN where invalid; ``axis`` str.
``points``
    organised cloud dict: ``points`` (H, W, 3) mm (NaN invalid), ``valid`` (H, W)
    bool, ``modulation`` and ``intensity`` (H, W) or None, optional ``normals``
    (H, W, 3).
``calibration``
    dict: ``camera`` and ``projector`` :class:`~fringescan.processing.camera.PinholeModel`.
``height``
    (H, W) float64 height above the reference plane, mm.
``path``
    str, a file-system path.
``any``
    anything.

Plugins may add types with :func:`register_port_type`.

Cache keys
----------
A node's key hashes its type, version, the values of its parameters with
``affects_result=True`` and the *content* hashes of its inputs. The output of a
cached node is identified by ``hash(key, port)`` (same key, same result); the
output of a node with ``cacheable = False`` (a node that reads files) is hashed
by content, so a re-capture saved to the same folder changes every key
downstream. A dict carrying a ``"content_hash"`` string is identified by that
string (the reading node promises it covers what it read).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from fringescan.processing.progress import (
    Cancelled,
    Progress,
    SubProgress,
    check_cancelled,
    ensure_progress,
)

if TYPE_CHECKING:
    from fringescan.plugins.registry import Registry

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "PARAM_TYPES",
    "PORT_TYPES",
    "Graph",
    "GraphError",
    "Node",
    "Param",
    "PluginError",
    "Port",
    "ExecutionContext",
    "ResultCache",
    "content_hash",
    "register_port_type",
    "validate_graph_document",
]

FORMAT = "fringescan-graph"
FORMAT_VERSION = 1

PORT_TYPES: dict[str, str] = {
    "frames": "one view's captured fringe stacks (dict, see module docstring)",
    "image": "(H, W) float64 intensity",
    "phase_set": "wrapped phases of several periods, coarse -> fine, with modulation",
    "phase": "(H, W) float64 phase, rad",
    "modulation": "(H, W) float64 fringe modulation, camera counts",
    "mask": "(H, W) bool, True where valid",
    "absolute_phase": "dict: phase (H, W) rad, period_px, axis",
    "projector_coord": "dict: coord (H, W) projector px, axis",
    "points": "organised cloud dict: points (H, W, 3) mm, valid, modulation, intensity",
    "calibration": "dict: camera, projector PinholeModel",
    "height": "(H, W) float64 height, mm",
    "path": "str, a file-system path",
    "report": "dict of named figures and arrays (statistics, fits, profiles) for display",
    "any": "anything",
}

PARAM_TYPES = ("float", "int", "bool", "str", "choice", "list[float]")
#: ``(stored unit, display unit) -> factor``: a node declares ``unit="rad",
#: display_unit="deg"`` and front ends show and accept degrees.
DISPLAY_SCALES: dict[tuple[str, str], float] = {
    ("rad", "deg"): 180.0 / math.pi, ("mm", "um"): 1000.0, ("mm", "m"): 1e-3,
    ("m", "mm"): 1000.0, ("s", "ms"): 1000.0, ("", "%"): 100.0,
}
#: Unit symbols in words, for tooltips.
UNIT_WORDS = {"mm": "millimetres (mm)", "um": "micrometres (um)", "m": "metres (m)",
              "rad": "radians (rad)", "deg": "degrees", "px": "pixels (px)",
              "counts": "camera counts", "s": "seconds", "ms": "milliseconds", "%": "percent"}

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TYPE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_NODE_ID = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


class PluginError(Exception):
    """A node declaration is wrong (raised when the plugin loads, not when it runs)."""


class GraphError(RuntimeError):
    """A graph cannot run, or one of its nodes failed (``node_id`` names it)."""

    def __init__(self, message: str, node_id: str | None = None) -> None:
        super().__init__(message)
        self.node_id = node_id


def register_port_type(name: str, description: str) -> None:
    """Add a port type to the vocabulary (for plugins carrying new kinds of data).

    Raises
    ------
    PluginError
        If ``name`` is not an identifier or is already declared differently.

    Examples
    --------
    >>> register_port_type("phase", PORT_TYPES["phase"])  # re-declaring the same is fine
    """
    if not isinstance(name, str) or not _IDENT.match(name):
        raise PluginError(f"port type name must be an identifier, got {name!r}")
    if name in PORT_TYPES and PORT_TYPES[name] != description:
        raise PluginError(f"port type {name!r} is already declared as {PORT_TYPES[name]!r}")
    PORT_TYPES[name] = description


# --------------------------------------------------------------------------- declarations
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_)
    )


def _scalable(v: Any) -> bool:
    if isinstance(v, (list, tuple)):
        return all(_is_number(x) for x in v)
    return _is_number(v)


@dataclass(frozen=True)
class Param:
    """A declared node parameter.

    Parameters
    ----------
    name : str
        Identifier, unique within the node.
    type : str
        One of ``"float", "int", "bool", "str", "choice", "list[float]"``.
    default : Any
        Default value; must pass :meth:`validate` (checked when the node type is
        declared, so a bad default fails at plugin load).
    range : (min, max) or None
        Inclusive bounds for ``float``, ``int`` and each item of ``list[float]``.
    choices : tuple of str or None
        Allowed values of a ``choice``.
    unit : str
        Unit of the value (``"rad"``, ``"px"``, ``"mm"``, ``"counts"``, ...), ``""``
        for none.
    description : str
        One line for tooltips and ``--help``.
    affects_result : bool
        False for parameters that cannot change the outputs (they are left out of
        cache keys).
    optional : bool
        True if ``None`` is allowed (meaning "automatic" / "not used").

    Examples
    --------
    >>> p = Param("threshold", "float", 1.0, range=(0.0, 6.3), unit="rad")
    >>> p.validate(2)
    2.0
    >>> p.validate(7.0)
    Traceback (most recent call last):
    ...
    ValueError: parameter 'threshold' must lie in [0.0, 6.3] rad, got 7.0
    """

    name: str
    type: str
    default: Any = None
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None
    unit: str = ""
    description: str = ""
    affects_result: bool = True
    optional: bool = False
    label: str = ""
    display_unit: str = ""
    kind: str = ""

    def display_label(self) -> str:
        """The name a person reads: ``label``, or the identifier in words.

        Examples
        --------
        >>> Param("min_fitness", "float", 0.3).display_label()
        'min fitness'
        >>> Param("eps", "float", 1.0, label="neighbourhood radius").display_label()
        'neighbourhood radius'
        """
        return self.label or self.name.replace("_", " ")

    def shown_unit(self) -> str:
        """The unit values are shown in (``display_unit`` when declared, else ``unit``)."""
        return self.display_unit or self.unit

    def display_scale(self) -> float:
        """Factor from the stored unit to :meth:`shown_unit` (1 when they are the same).

        Examples
        --------
        >>> round(Param("a", "float", 0.0, unit="rad", display_unit="deg").display_scale(), 4)
        57.2958
        """
        if not self.display_unit or self.display_unit == self.unit:
            return 1.0
        return DISPLAY_SCALES[(self.unit, self.display_unit)]

    def to_display(self, value: Any) -> Any:
        """A stored value in display units (numbers scaled, others unchanged)."""
        k = self.display_scale()
        if k == 1.0 or not _scalable(value):
            return value
        if isinstance(value, (list, tuple)):
            return [float(v) * k for v in value]
        return float(value) * k

    def from_display(self, value: Any) -> Any:
        """A value typed in display units, back in the stored unit."""
        k = self.display_scale()
        if k == 1.0 or not _scalable(value):
            return value  # text that is no number is left for validate() to refuse
        if isinstance(value, (list, tuple)):
            return [float(v) / k for v in value]
        return float(value) / k

    def path_kind(self) -> str:
        """``"folder"``, ``"file"``, ``"save"`` for path parameters, ``""`` otherwise.

        ``kind`` when declared; else a ``str`` parameter called ``path``,
        ``session`` or ``reference``, or described as a folder or file, is one
        (so nodes declared before ``kind`` existed get a browse button too).

        Examples
        --------
        >>> Param("path", "str", "", description="session folder").path_kind()
        'folder'
        >>> Param("reference", "str", "", description="reference mesh file").path_kind()
        'file'
        >>> Param("name", "str", "points").path_kind()
        ''
        """
        if self.kind:
            return self.kind
        if self.type != "str":
            return ""
        words = self.description.lower()
        if "folder" in words or "directory" in words:
            return "folder"
        if "output file" in words:
            return "save"
        if "file" in words or self.name in ("path", "session", "reference"):
            return "file"
        return ""

    def range_text(self) -> str:
        """The range in display units, in words (``""`` without a range).

        Examples
        --------
        >>> Param("t", "float", 1.0, range=(0.0, 3.141592653589793), unit="rad",
        ...       display_unit="deg").range_text()
        'from 0 to 180 deg'
        """
        if self.range is None:
            return ""
        lo, hi = (self.to_display(v) for v in self.range)
        u = self.shown_unit()
        return f"from {lo:.6g} to {hi:.6g}" + (f" {u}" if u else "")

    def help_text(self) -> str:
        """Tooltip text: label, description, unit, range, default, in words."""
        lines = [self.display_label() + (f" ({self.name})" if self.label else "")]
        if self.description:
            lines.append(self.description)
        if self.shown_unit():
            lines.append(f"unit: {UNIT_WORDS.get(self.shown_unit(), self.shown_unit())}")
        if self.range is not None:
            lines.append(f"allowed: {self.range_text()}")
        if self.type == "choice" and self.choices:
            lines.append("one of: " + ", ".join(self.choices))
        if self.optional:
            lines.append("leave empty for automatic / not used")
        if not self.affects_result:
            lines.append("does not change the result")
        return "\n".join(lines)

    def _range_text(self) -> str:
        lo, hi = self.range  # type: ignore[misc]
        return f"[{lo}, {hi}]" + (f" {self.unit}" if self.unit else "")

    def _check_range(self, v: float) -> None:
        if self.range is not None and not (self.range[0] <= v <= self.range[1]):
            raise ValueError(
                f"parameter {self.name!r} must lie in {self._range_text()}, got {v!r}"
            )

    def validate(self, value: Any) -> Any:
        """Return ``value`` converted to the declared type, or raise ValueError.

        Raises
        ------
        ValueError
            Wrong type, outside ``range``, not one of ``choices``, NaN, or None
            for a non-optional parameter.
        """
        n = self.name
        if value is None:
            if self.optional:
                return None
            raise ValueError(f"parameter {n!r} ({self.type}) is required, got None")
        t = self.type
        if t == "float":
            if not _is_number(value):
                raise ValueError(f"parameter {n!r} expects a float, got {type(value).__name__}")
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"parameter {n!r} must be finite, got {v!r}")
            self._check_range(v)
            return v
        if t == "int":
            if isinstance(value, (float, np.floating)) and float(value).is_integer():
                value = int(value)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
                raise ValueError(f"parameter {n!r} expects an int, got {value!r}")
            v = int(value)
            self._check_range(v)
            return v
        if t == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"parameter {n!r} expects a bool, got {value!r}")
            return bool(value)
        if t == "str":
            if not isinstance(value, str):
                raise ValueError(f"parameter {n!r} expects a str, got {type(value).__name__}")
            return value
        if t == "choice":
            if value not in (self.choices or ()):
                raise ValueError(
                    f"parameter {n!r} must be one of {list(self.choices or ())}, got {value!r}"
                )
            return value
        if t == "list[float]":
            if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                raise ValueError(f"parameter {n!r} expects a list of floats, got {value!r}")
            out = []
            for item in value:
                if not _is_number(item) or not math.isfinite(float(item)):
                    raise ValueError(
                        f"parameter {n!r} expects finite floats, got item {item!r}"
                    )
                self._check_range(float(item))
                out.append(float(item))
            return out
        raise ValueError(f"parameter {n!r} has unknown type {t!r}")  # pragma: no cover

    def check_declaration(self) -> None:
        """Raise :class:`PluginError` if this declaration is inconsistent."""
        if not isinstance(self.name, str) or not _IDENT.match(self.name):
            raise PluginError(f"parameter name must be an identifier, got {self.name!r}")
        if self.type not in PARAM_TYPES:
            raise PluginError(
                f"parameter {self.name!r}: type {self.type!r} is not one of {list(PARAM_TYPES)}"
            )
        if self.range is not None:
            if self.type not in ("float", "int", "list[float]"):
                raise PluginError(f"parameter {self.name!r}: a range needs a numeric type")
            if (len(self.range) != 2 or not all(_is_number(r) for r in self.range)
                    or self.range[0] > self.range[1]):
                raise PluginError(
                    f"parameter {self.name!r}: range must be (min, max) with min <= max, "
                    f"got {self.range!r}"
                )
        if self.type == "choice":
            if not self.choices or not all(isinstance(c, str) for c in self.choices):
                raise PluginError(f"parameter {self.name!r}: a choice needs str choices")
        elif self.type == "str" and self.choices is not None:
            # suggestions of a free text (a built-in mesh name or a mesh file)
            if not all(isinstance(c, str) for c in self.choices):
                raise PluginError(f"parameter {self.name!r}: suggestions must be str")
        elif self.choices is not None:
            raise PluginError(f"parameter {self.name!r}: choices only apply to types "
                              "'choice' and 'str' (suggestions)")
        if self.display_unit and (self.unit, self.display_unit) not in DISPLAY_SCALES \
                and self.display_unit != self.unit:
            raise PluginError(f"parameter {self.name!r}: cannot show {self.unit!r} as "
                              f"{self.display_unit!r} (known: {sorted(DISPLAY_SCALES)})")
        if self.kind not in ("", "folder", "file", "save"):
            raise PluginError(f"parameter {self.name!r}: kind must be '', 'folder', 'file' "
                              f"or 'save', got {self.kind!r}")
        try:
            self.validate(self.default)
        except ValueError as exc:
            raise PluginError(f"invalid default: {exc}") from None

    def to_dict(self) -> dict:
        """Plain-JSON description (for the GUI and ``--help``)."""
        d = dataclasses.asdict(self)
        d["range"] = list(self.range) if self.range is not None else None
        d["choices"] = list(self.choices) if self.choices is not None else None
        return d


@dataclass(frozen=True)
class Port:
    """A declared input or output of a node.

    Examples
    --------
    >>> Port("phase", "phase", "wrapped phase, rad").optional
    False
    """

    name: str
    type: str
    description: str = ""
    optional: bool = False

    def check_declaration(self) -> None:
        """Raise :class:`PluginError` if the name or type is wrong."""
        if not isinstance(self.name, str) or not _IDENT.match(self.name):
            raise PluginError(f"port name must be an identifier, got {self.name!r}")
        if self.type not in PORT_TYPES:
            raise PluginError(
                f"port {self.name!r}: type {self.type!r} is not a declared port type "
                f"({sorted(PORT_TYPES)}); see register_port_type"
            )


def types_compatible(output_type: str, input_type: str) -> bool:
    """True if an output of ``output_type`` may feed an input of ``input_type``.

    Examples
    --------
    >>> types_compatible("phase", "phase"), types_compatible("phase", "any")
    (True, True)
    >>> types_compatible("phase", "height")
    False
    """
    return output_type == input_type or "any" in (output_type, input_type)


class Node:
    """Base class of node types; subclasses declare themselves as class attributes.

    Class attributes
    ----------------
    type_name : str
        Unique dotted name, e.g. ``"phase.phase_set"``.
    version : int
        Bumped whenever parameters or results change meaning; files saved with
        an older version are passed through :meth:`migrate`.
    category, description : str
        For the node palette.
    inputs, outputs : tuple of Port
    params : tuple of Param
    cacheable : bool
        False for nodes with side effects or that read files (always re-run;
        their outputs are hashed by content).

    The declaration is checked when the subclass is created
    (:meth:`check_declaration`, raising :class:`PluginError`), so a broken
    plugin fails at load time. ``run`` must not modify its inputs.

    Examples
    --------
    >>> class Scale(Node):
    ...     type_name = "example.scale"
    ...     inputs = (Port("image", "image"),)
    ...     outputs = (Port("image", "image"),)
    ...     params = (Param("gain", "float", 2.0, range=(0.0, 10.0)),)
    ...     def run(self, inputs, params, progress):
    ...         return {"image": inputs["image"] * params["gain"]}
    >>> Scale.defaults()
    {'gain': 2.0}
    """

    type_name: ClassVar[str] = ""
    version: ClassVar[int] = 1
    category: ClassVar[str] = ""
    description: ClassVar[str] = ""
    inputs: ClassVar[tuple[Port, ...]] = ()
    outputs: ClassVar[tuple[Port, ...]] = ()
    params: ClassVar[tuple[Param, ...]] = ()
    cacheable: ClassVar[bool] = True
    #: True for a node that runs a sub-graph per item (per view) and reports each item's
    #: state through :attr:`context` (editors draw those states on the node).
    aggregate: ClassVar[bool] = False
    #: The id of this instance in the running graph (set by :meth:`Graph.execute`), so a
    #: message can name the exact override, e.g. ``--set unwrap.extent_px=1920``.
    node_id: str = ""
    #: What :meth:`Graph.execute` lends a running node (an :class:`ExecutionContext`): the
    #: run's cache and registry, so an aggregate node can run a sub-graph per item with the
    #: same cache, and ``report`` for per-item states (``"view 3"``: done, failed, cached).
    context: ExecutionContext | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("type_name"):
            cls.check_declaration()

    @classmethod
    def check_declaration(cls) -> None:
        """Raise :class:`PluginError` naming the node if its declaration is wrong."""
        where = f"node type {cls.type_name!r} ({cls.__module__}.{cls.__qualname__})"
        try:
            if not isinstance(cls.type_name, str) or not _TYPE_NAME.match(cls.type_name):
                raise PluginError(f"type_name must be a dotted identifier, got {cls.type_name!r}")
            if not isinstance(cls.version, int) or isinstance(cls.version, bool) or cls.version < 1:
                raise PluginError(f"version must be an int >= 1, got {cls.version!r}")
            for kind in ("inputs", "outputs", "params"):
                items = getattr(cls, kind)
                if not isinstance(items, tuple):
                    raise PluginError(f"{kind} must be a tuple, got {type(items).__name__}")
                want = Param if kind == "params" else Port
                names = set()
                for item in items:
                    if not isinstance(item, want):
                        raise PluginError(f"{kind} must hold {want.__name__} objects, got {item!r}")
                    item.check_declaration()
                    if item.name in names:
                        raise PluginError(f"duplicate {kind[:-1]} name {item.name!r}")
                    names.add(item.name)
            if cls.run is Node.run:
                raise PluginError("run() is not implemented")
        except PluginError as exc:
            raise PluginError(f"{where}: {exc}") from None

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """Parameter defaults ``{name: value}`` (copies)."""
        return {p.name: copy.deepcopy(p.default) for p in cls.params}

    @classmethod
    def param(cls, name: str) -> Param:
        """The declared :class:`Param` called ``name`` (KeyError if none)."""
        for p in cls.params:
            if p.name == name:
                return p
        raise KeyError(
            f"node type {cls.type_name!r} has no parameter {name!r}; "
            f"it has {[p.name for p in cls.params]}"
        )

    @classmethod
    def input(cls, name: str) -> Port:
        """The declared input :class:`Port` called ``name`` (KeyError if none)."""
        for p in cls.inputs:
            if p.name == name:
                return p
        raise KeyError(f"node type {cls.type_name!r} has no input {name!r}; "
                       f"it has {[p.name for p in cls.inputs]}")

    @classmethod
    def output(cls, name: str) -> Port:
        """The declared output :class:`Port` called ``name`` (KeyError if none)."""
        for p in cls.outputs:
            if p.name == name:
                return p
        raise KeyError(f"node type {cls.type_name!r} has no output {name!r}; "
                       f"it has {[p.name for p in cls.outputs]}")

    @classmethod
    def migrate(cls, params: dict[str, Any], from_version: int) -> dict[str, Any]:
        """Convert parameters saved by an older ``from_version`` to the current one.

        The default keeps them unchanged; override when a version renames,
        rescales or removes parameters.
        """
        return params

    @classmethod
    def describe(cls) -> dict:
        """Plain-JSON description of the node type (for the GUI and the CLI)."""
        return {
            "type": cls.type_name,
            "version": cls.version,
            "category": cls.category,
            "description": cls.description,
            "inputs": [dataclasses.asdict(p) for p in cls.inputs],
            "outputs": [dataclasses.asdict(p) for p in cls.outputs],
            "params": [p.to_dict() for p in cls.params],
        }

    def run(self, inputs: dict[str, Any], params: dict[str, Any],
            progress: Progress) -> dict[str, Any]:
        """Compute the outputs ``{port: value}`` from ``inputs`` and ``params``."""
        raise NotImplementedError


# --------------------------------------------------------------------------- hashing
def _feed(h: Any, value: Any) -> None:
    if value is None:
        h.update(b"N")
    elif isinstance(value, (bool, np.bool_)):
        h.update(b"b1" if value else b"b0")
    elif isinstance(value, (int, np.integer)):
        h.update(b"i" + str(int(value)).encode())
    elif isinstance(value, (float, np.floating)):
        h.update(b"f" + repr(float(value)).encode())
    elif isinstance(value, str):
        b = value.encode()
        h.update(b"s%d:" % len(b) + b)
    elif isinstance(value, bytes):
        h.update(b"y%d:" % len(value) + value)
    elif isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        if a.dtype.hasobject:
            for item in a.ravel():
                _feed(h, item)
        else:
            h.update(memoryview(a).cast("B"))
    elif isinstance(value, Mapping):
        ch = value.get("content_hash")
        if isinstance(ch, str) and ch:
            # the node that read the files vouches that content_hash covers them
            h.update(b"H" + ch.encode())
            _feed(h, sorted(repr(k) for k in value))
            return
        items = sorted(value.items(), key=lambda kv: repr(kv[0]))
        h.update(b"d%d" % len(items))
        for k, v in items:
            _feed(h, k)
            _feed(h, v)
    elif isinstance(value, (list, tuple)):
        h.update((b"l" if isinstance(value, list) else b"t") + b"%d" % len(value))
        for item in value:
            _feed(h, item)
    elif hasattr(value, "to_dict") and callable(value.to_dict):
        h.update(b"o" + type(value).__qualname__.encode())
        _feed(h, value.to_dict())
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(b"c" + type(value).__qualname__.encode())
        _feed(h, {f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    else:
        raise TypeError(f"cannot hash the content of a {type(value).__name__}")


def content_hash(value: Any) -> str:
    """Hash of a value's content: arrays by dtype, shape and bytes, containers recursively.

    Objects with ``to_dict()`` (``PinholeModel``, calibrations) hash by that
    dict, dataclasses by their fields; a dict holding a ``"content_hash"`` str
    hashes by that string and its keys.

    Raises
    ------
    TypeError
        For values of a kind it cannot hash.

    Examples
    --------
    >>> a = np.arange(6.0).reshape(2, 3)
    >>> content_hash(a) == content_hash(a.copy()), content_hash(a) == content_hash(a.T)
    (True, False)
    >>> content_hash({"x": 1, "y": [1.0]}) == content_hash({"y": [1.0], "x": 1})
    True
    """
    h = hashlib.blake2b(digest_size=20)
    _feed(h, value)
    return h.hexdigest()


def _array_bytes(value: Any) -> int:
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, Mapping):
        return sum(_array_bytes(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(_array_bytes(v) for v in value)
    return 0


class ResultCache:
    """In-memory LRU cache of node outputs keyed by content.

    Parameters
    ----------
    max_entries : int
        Most node results kept.
    max_bytes : int or None
        Most array bytes kept (the newest entry is always kept).

    Attributes
    ----------
    hits, misses : int
        Lookups that found / did not find a result.

    Examples
    --------
    >>> c = ResultCache(max_entries=1)
    >>> c.put("a", {"x": 1}); c.put("b", {"x": 2})
    >>> c.get("a") is None, c.get("b"), (c.hits, c.misses)
    (True, {'x': 2}, (1, 1))
    """

    def __init__(self, max_entries: int = 64, max_bytes: int | None = None) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = int(max_entries)
        self.max_bytes = max_bytes
        self._data: OrderedDict[str, tuple[dict, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: str) -> dict | None:
        """The stored outputs for ``key`` (marking it recently used), or None."""
        with self._lock:
            entry = self._data.get(key)
            if entry is None:
                self.misses += 1
                return None
            self._data.move_to_end(key)
            self.hits += 1
            return dict(entry[0])

    def put(self, key: str, outputs: dict) -> None:
        """Store ``outputs`` under ``key``, evicting least recently used entries."""
        with self._lock:
            self._data[key] = (dict(outputs), _array_bytes(outputs))
            self._data.move_to_end(key)
            while len(self._data) > self.max_entries:
                self._data.popitem(last=False)
            if self.max_bytes is not None:
                while len(self._data) > 1 and self.nbytes > self.max_bytes:
                    self._data.popitem(last=False)

    @property
    def nbytes(self) -> int:
        """Array bytes held."""
        return sum(n for _, n in self._data.values())

    def clear(self) -> None:
        """Drop every entry (counters are kept)."""
        with self._lock:
            self._data.clear()

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: object) -> bool:
        return key in self._data


# --------------------------------------------------------------------------- the graph
@dataclass
class ExecutionContext:
    """What a running node may use besides its inputs (see :attr:`Node.context`).

    Attributes
    ----------
    cache : ResultCache or None
        The run's cache (a sub-graph run with it shares cached results).
    registry : Registry
        Where the running graph looks up node types.
    node_id : str
        The running node.
    observer : callable or None
        ``observer(node_id, item, state, detail)`` of :meth:`Graph.execute`.
    """

    cache: ResultCache | None
    registry: Any
    node_id: str
    observer: Any = None

    def report(self, item: str, state: str, detail: str = "") -> None:
        """State of one item of an aggregate node (``"view 3"``, ``"done"``, why)."""
        if self.observer is not None:
            self.observer(self.node_id, item, state, detail)


@dataclass
class _NodeEntry:
    id: str
    type: str
    version: int
    params: dict[str, Any]
    cls: type[Node] | None = None  # None when the type is not registered


@dataclass
class _Link:
    src: str
    src_port: str
    dst: str
    dst_port: str

    @property
    def text(self) -> str:
        return f"{self.src}.{self.src_port} -> {self.dst}.{self.dst_port}"


def _split_ref(ref: str) -> tuple[str, str]:
    if not isinstance(ref, str) or ref.count(".") != 1:
        raise ValueError(f"a port reference is 'node_id.port', got {ref!r}")
    node_id, port = ref.split(".")
    if not node_id or not port:
        raise ValueError(f"a port reference is 'node_id.port', got {ref!r}")
    return node_id, port


def _shown(value: Any) -> str:
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def validate_graph_document(data: Any) -> list[str]:
    """The structural problems of a graph file, one ``PATH: problem`` line each (empty if none).

    The schema: an object with ``format`` ``"fringescan-graph"``, an integer
    ``version``, ``nodes`` a list of objects with a unique identifier ``id``, a
    dotted ``type``, an optional integer ``version`` and an optional object
    ``params``; ``links`` a list of objects with ``from`` and ``to`` port
    references ``"node.port"``; ``outputs`` a list of port references. Node
    types, ports and parameter values are checked later (:meth:`Graph.validate`,
    :meth:`Param.validate`), against the installed node declarations.

    Examples
    --------
    >>> validate_graph_document({"format": "fringescan-graph", "version": 1,
    ...     "nodes": [{"id": "a", "type": "phase.phase_set", "params": []}],
    ...     "links": [{"from": "a.phase_set"}], "outputs": ["a"]})  # doctest: +NORMALIZE_WHITESPACE
    ['nodes[0].params: expected an object of parameter values, got []',
     'links[0].to: required entry is missing (a port reference "node.port")',
     'outputs[0]: expected a port reference "node.port", got "a"']
    """
    if not isinstance(data, Mapping):
        return [f"expected a JSON object at the top, got {_shown(data)[:40]}"]
    problems: list[str] = []
    if data.get("format") != FORMAT:
        problems.append(f"format: expected {_shown(FORMAT)}, got {_shown(data.get('format'))}")
    version = data.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        problems.append(f"version: expected an integer >= 1, got {_shown(version)}")

    def ref_ok(v: Any) -> bool:
        try:
            _split_ref(v)
        except ValueError:
            return False
        return True

    def listed(key: str) -> list:
        v = data.get(key, [])
        if not isinstance(v, list):
            problems.append(f"{key}: expected a list, got {_shown(v)[:40]}")
            return []
        return v

    ids: dict[str, int] = {}
    for i, nd in enumerate(listed("nodes")):
        path = f"nodes[{i}]"
        if not isinstance(nd, Mapping):
            problems.append(f"{path}: expected an object (a node), got {_shown(nd)[:40]}")
            continue
        nid = nd.get("id")
        if "id" not in nd:
            problems.append(f"{path}.id: required entry is missing (a node id)")
        elif not isinstance(nid, str) or not _NODE_ID.match(nid):
            problems.append(f"{path}.id: expected an identifier (letters, digits, _ and -), "
                            f"got {_shown(nid)}")
        elif nid in ids:
            problems.append(f"{path}.id: {_shown(nid)} is also the id of nodes[{ids[nid]}]")
        else:
            ids[nid] = i
        t = nd.get("type")
        if "type" not in nd:
            problems.append(f"{path}.type: required entry is missing (a node type)")
        elif not isinstance(t, str) or not _TYPE_NAME.match(t):
            problems.append(f"{path}.type: expected a dotted node type, got {_shown(t)}")
        v = nd.get("version", 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            problems.append(f"{path}.version: expected an integer >= 1, got {_shown(v)}")
        if not isinstance(nd.get("params", {}), Mapping):
            problems.append(f"{path}.params: expected an object of parameter values, got "
                            f"{_shown(nd.get('params'))[:40]}")
    for i, ld in enumerate(listed("links")):
        path = f"links[{i}]"
        if not isinstance(ld, Mapping):
            problems.append(f"{path}: expected an object with 'from' and 'to', got "
                            f"{_shown(ld)[:40]}")
            continue
        for end in ("from", "to"):
            if end not in ld:
                problems.append(f'{path}.{end}: required entry is missing (a port reference '
                                f'"node.port")')
            elif not ref_ok(ld[end]):
                problems.append(f'{path}.{end}: expected a port reference "node.port", got '
                                f'{_shown(ld[end])}')
    for i, ref in enumerate(listed("outputs")):
        if not ref_ok(ref):
            problems.append(f'outputs[{i}]: expected a port reference "node.port", got '
                            f'{_shown(ref)}')
    return problems


class Graph:
    """A processing graph: node instances, links between their ports and declared outputs.

    Parameters
    ----------
    registry : Registry, optional
        Where node types are looked up; :func:`~fringescan.plugins.registry.default_registry`
        when omitted.

    Examples
    --------
    >>> from fringescan.plugins.graph import Graph, Node, Param, Port
    >>> from fringescan.plugins.registry import Registry
    >>> class Const(Node):
    ...     type_name = "doc.const"
    ...     outputs = (Port("image", "image"),)
    ...     params = (Param("value", "float", 1.0),)
    ...     def run(self, inputs, params, progress):
    ...         return {"image": np.full((2, 2), params["value"])}
    >>> class Double(Node):
    ...     type_name = "doc.double"
    ...     inputs = (Port("image", "image"),)
    ...     outputs = (Port("image", "image"),)
    ...     def run(self, inputs, params, progress):
    ...         return {"image": 2 * inputs["image"]}
    >>> reg = Registry(); reg.register(Const); reg.register(Double)
    True
    True
    >>> g = Graph(registry=reg)
    >>> a = g.add_node("doc.const", {"value": 3.0}); b = g.add_node("doc.double")
    >>> g.connect(f"{a}.image", f"{b}.image")
    >>> g.validate()
    []
    >>> g.execute()[b]["image"].tolist()
    [[6.0, 6.0], [6.0, 6.0]]
    """

    def __init__(self, registry: Registry | None = None) -> None:
        if registry is None:
            from fringescan.plugins.registry import default_registry

            registry = default_registry()
        self.registry = registry
        self._nodes: dict[str, _NodeEntry] = {}
        self._links: list[_Link] = []
        self.outputs: list[str] = []

    def __repr__(self) -> str:
        return f"Graph({len(self._nodes)} nodes, {len(self._links)} links)"

    # --- structure -------------------------------------------------------
    @property
    def node_ids(self) -> list[str]:
        """Node ids in insertion order."""
        return list(self._nodes)

    @property
    def links(self) -> list[tuple[str, str]]:
        """Links as ``("src.port", "dst.port")`` pairs."""
        return [(f"{k.src}.{k.src_port}", f"{k.dst}.{k.dst_port}") for k in self._links]

    def node_type(self, node_id: str) -> str:
        """The type name of node ``node_id``."""
        return self._entry(node_id).type

    def node_class(self, node_id: str) -> type[Node]:
        """The :class:`Node` subclass of ``node_id`` (GraphError if its type is unknown)."""
        e = self._entry(node_id)
        if e.cls is None:
            raise GraphError(f"node {node_id!r} has unknown type {e.type!r}", node_id)
        return e.cls

    def params(self, node_id: str) -> dict[str, Any]:
        """A copy of the parameter values of ``node_id``."""
        return copy.deepcopy(self._entry(node_id).params)

    def _entry(self, node_id: str) -> _NodeEntry:
        try:
            return self._nodes[node_id]
        except KeyError:
            raise KeyError(f"no node {node_id!r} in the graph; nodes: {list(self._nodes)}"
                           ) from None

    def _lookup(self, type_name: str) -> type[Node] | None:
        try:
            return self.registry.get(type_name)
        except KeyError:
            return None

    def _new_id(self, type_name: str) -> str:
        base = re.sub(r"[^A-Za-z0-9_]", "_", type_name.split(".")[-1]) or "node"
        if not re.match(r"[A-Za-z_]", base):
            base = "n_" + base
        if base not in self._nodes:
            return base
        i = 2
        while f"{base}_{i}" in self._nodes:
            i += 1
        return f"{base}_{i}"

    def add_node(self, type_name: str, params: Mapping[str, Any] | None = None,
                 node_id: str | None = None) -> str:
        """Add a node of a registered type; returns its id.

        Raises
        ------
        KeyError
            Unknown node type.
        ValueError
            Bad or duplicate ``node_id``, unknown parameter or invalid value.
        """
        cls = self._lookup(type_name)
        if cls is None:
            raise KeyError(f"unknown node type {type_name!r}; known: {self.registry.types()}")
        if node_id is None:
            node_id = self._new_id(type_name)
        if not isinstance(node_id, str) or not _NODE_ID.match(node_id):
            raise ValueError(f"node id must match [A-Za-z_][A-Za-z0-9_-]*, got {node_id!r}")
        if node_id in self._nodes:
            raise ValueError(f"a node with id {node_id!r} already exists")
        values = cls.defaults()
        entry = _NodeEntry(node_id, type_name, cls.version, values, cls)
        for name, value in (params or {}).items():
            values[name] = self._checked_param(entry, name, value)
        self._nodes[node_id] = entry
        return node_id

    def remove_node(self, node_id: str) -> None:
        """Remove a node with its links and declared outputs."""
        self._entry(node_id)
        del self._nodes[node_id]
        self._links = [k for k in self._links if node_id not in (k.src, k.dst)]
        self.outputs = [o for o in self.outputs if o.split(".")[0] != node_id]

    def _checked_param(self, entry: _NodeEntry, name: str, value: Any) -> Any:
        if entry.cls is None:
            raise ValueError(f"node {entry.id!r} has unknown type {entry.type!r}")
        try:
            p = entry.cls.param(name)
        except KeyError as exc:
            raise ValueError(f"node {entry.id!r}: {exc.args[0]}") from None
        try:
            return p.validate(value)
        except ValueError as exc:
            raise ValueError(f"node {entry.id!r} ({entry.type}): {exc}") from None

    def set_param(self, node_id: str, name: str, value: Any) -> None:
        """Set a parameter after checking type, range and choices (ValueError otherwise)."""
        entry = self._entry(node_id)
        entry.params[name] = self._checked_param(entry, name, value)

    def _port(self, node_id: str, port: str, kind: str) -> Port:
        cls = self.node_class(node_id)
        try:
            return cls.output(port) if kind == "output" else cls.input(port)
        except KeyError as exc:
            raise ValueError(f"node {node_id!r}: {exc.args[0]}") from None

    def _reachable(self, start: str, goal: str) -> bool:
        """True if ``goal`` can be reached from ``start`` following links downstream."""
        seen, todo = set(), [start]
        while todo:
            n = todo.pop()
            if n == goal:
                return True
            if n in seen:
                continue
            seen.add(n)
            todo.extend(k.dst for k in self._links if k.src == n)
        return False

    def connect(self, src: str, dst: str, *, replace: bool = False) -> None:
        """Link output ``"node.port"`` to input ``"node.port"``.

        Raises
        ------
        ValueError
            Unknown node or port, port types differ (the message names both),
            the input is already linked (unless ``replace``), or the link would
            close a cycle.
        """
        s, sp = _split_ref(src)
        d, dp = _split_ref(dst)
        out_port = self._port(s, sp, "output")
        in_port = self._port(d, dp, "input")
        if not types_compatible(out_port.type, in_port.type):
            raise ValueError(
                f"cannot link {src} -> {dst}: output type {out_port.type!r} does not match "
                f"input type {in_port.type!r}"
            )
        if s == d or self._reachable(d, s):
            raise ValueError(f"cannot link {src} -> {dst}: it would create a cycle")
        existing = [k for k in self._links if k.dst == d and k.dst_port == dp]
        if existing and not replace:
            raise ValueError(f"input {dst} is already linked from "
                             f"{existing[0].src}.{existing[0].src_port}; disconnect it first")
        self._links = [k for k in self._links if not (k.dst == d and k.dst_port == dp)]
        self._links.append(_Link(s, sp, d, dp))

    def disconnect(self, src: str, dst: str) -> None:
        """Remove the link ``src -> dst`` (ValueError if there is none)."""
        s, sp = _split_ref(src)
        d, dp = _split_ref(dst)
        before = len(self._links)
        self._links = [k for k in self._links if (k.src, k.src_port, k.dst, k.dst_port)
                       != (s, sp, d, dp)]
        if len(self._links) == before:
            raise ValueError(f"there is no link {src} -> {dst}")

    def add_output(self, ref: str) -> None:
        """Declare ``"node.port"`` a result of the graph (what a front end shows)."""
        n, p = _split_ref(ref)
        self._port(n, p, "output")
        if ref not in self.outputs:
            self.outputs.append(ref)

    # --- checks and order ------------------------------------------------
    def _cycle(self) -> list[str] | None:
        """One cycle as a list of node ids, or None."""
        color: dict[str, int] = dict.fromkeys(self._nodes, 0)
        stack: list[str] = []

        def visit(n: str) -> list[str] | None:
            color[n] = 1
            stack.append(n)
            for k in self._links:
                if k.src != n or k.dst not in color:
                    continue
                if color[k.dst] == 1:
                    return stack[stack.index(k.dst):] + [k.dst]
                if color[k.dst] == 0:
                    found = visit(k.dst)
                    if found:
                        return found
            stack.pop()
            color[n] = 2
            return None

        for n in self._nodes:
            if color[n] == 0:
                found = visit(n)
                if found:
                    return found
        return None

    def validate(self) -> list[str]:
        """Everything that stops the graph from running, as readable sentences (empty if none).

        Checks unknown node types, links to missing nodes or ports, port-type
        mismatches, inputs linked twice, required inputs left unlinked, cycles
        and declared outputs that do not exist.
        """
        problems = []
        for e in self._nodes.values():
            if e.cls is None:
                problems.append(f"node {e.id!r}: unknown node type {e.type!r} (plugin missing?)")
        linked: dict[tuple[str, str], int] = {}
        for k in self._links:
            ends = []
            for n, p, kind in ((k.src, k.src_port, "output"), (k.dst, k.dst_port, "input")):
                if n not in self._nodes:
                    problems.append(f"link {k.text}: no node {n!r}")
                    ends.append(None)
                    continue
                if self._nodes[n].cls is None:
                    ends.append(None)
                    continue
                try:
                    ends.append(self._port(n, p, kind))
                except ValueError as exc:
                    problems.append(f"link {k.text}: {exc}")
                    ends.append(None)
            if ends[0] is not None and ends[1] is not None and not types_compatible(
                    ends[0].type, ends[1].type):
                problems.append(f"link {k.text}: output type {ends[0].type!r} does not match "
                                f"input type {ends[1].type!r}")
            linked[(k.dst, k.dst_port)] = linked.get((k.dst, k.dst_port), 0) + 1
        for (n, p), count in linked.items():
            if count > 1:
                problems.append(f"input {n}.{p} is linked {count} times")
        for e in self._nodes.values():
            if e.cls is None:
                continue
            for port in e.cls.inputs:
                if not port.optional and (e.id, port.name) not in linked:
                    problems.append(f"node {e.id!r} ({e.type}): required input "
                                    f"{port.name!r} ({port.type}) is not linked")
        cycle = self._cycle()
        if cycle:
            problems.append("cycle: " + " -> ".join(cycle))
        for ref in self.outputs:
            try:
                n, p = _split_ref(ref)
                self._port(n, p, "output")
            except (ValueError, KeyError, GraphError) as exc:
                problems.append(f"graph output {ref!r}: {exc}")
        return problems

    def topological_order(self) -> list[str]:
        """Node ids so that every node comes after the nodes feeding it.

        Ties keep insertion order. Raises GraphError on a cycle.
        """
        indeg = dict.fromkeys(self._nodes, 0)
        for k in self._links:
            if k.src in indeg and k.dst in indeg:
                indeg[k.dst] += 1
        order, ready = [], [n for n in self._nodes if indeg[n] == 0]
        while ready:
            n = ready.pop(0)
            order.append(n)
            for k in self._links:
                if k.src == n and k.dst in indeg:
                    indeg[k.dst] -= 1
                    if indeg[k.dst] == 0:
                        ready.append(k.dst)
            ready.sort(key=list(self._nodes).index)
        if len(order) != len(self._nodes):
            raise GraphError("the graph has a cycle: " + " -> ".join(self._cycle() or []))
        return order

    # --- files -----------------------------------------------------------
    def to_dict(self) -> dict:
        """The versioned plain-JSON form (see :meth:`save`)."""
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "nodes": [{"id": e.id, "type": e.type, "version": e.version,
                       "params": copy.deepcopy(e.params)} for e in self._nodes.values()],
            "links": [{"from": f"{k.src}.{k.src_port}", "to": f"{k.dst}.{k.dst_port}"}
                      for k in self._links],
            "outputs": list(self.outputs),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], registry: Registry | None = None,
                  where: str | None = None) -> Graph:
        """Build a graph from :meth:`to_dict` output, migrating old node versions.

        Nodes of unknown types and dubious links are kept so that
        :meth:`validate` can report them.

        Raises
        ------
        ValueError
            Not a fringescan graph, a format version newer than this code
            supports, a node saved by a newer node version than installed, or
            invalid parameter values.
        """
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} document (missing \"format\": \"{FORMAT}\")")
        problems = validate_graph_document(data)
        if problems:
            raise ValueError(f"{where or 'the graph'} is not a valid graph file:\n  "
                             + "\n  ".join(problems))
        version = data.get("version")
        if not isinstance(version, int) or version < 1:
            raise ValueError(f"graph format version must be an int >= 1, got {version!r}")
        if version > FORMAT_VERSION:
            raise ValueError(
                f"graph format version {version} is newer than this fringescan supports "
                f"({FORMAT_VERSION}); update fringescan to open it"
            )
        g = cls(registry=registry)
        for nd in data.get("nodes", []):
            node_id, type_name = nd["id"], nd["type"]
            if not isinstance(node_id, str) or not _NODE_ID.match(node_id):
                raise ValueError(f"bad node id {node_id!r}")
            if node_id in g._nodes:
                raise ValueError(f"duplicate node id {node_id!r}")
            saved_version = int(nd.get("version", 1))
            params = dict(nd.get("params", {}))
            node_cls = g._lookup(type_name)
            if node_cls is None:
                g._nodes[node_id] = _NodeEntry(node_id, type_name, saved_version, params, None)
                continue
            if saved_version > node_cls.version:
                raise ValueError(
                    f"node {node_id!r} was saved by version {saved_version} of {type_name!r}, "
                    f"newer than the installed version {node_cls.version}; update the plugin"
                )
            if saved_version < node_cls.version:
                params = node_cls.migrate(params, saved_version)
            entry = _NodeEntry(node_id, type_name, node_cls.version, node_cls.defaults(), node_cls)
            for name, value in params.items():
                entry.params[name] = g._checked_param(entry, name, value)
            g._nodes[node_id] = entry
        for ld in data.get("links", []):
            s, sp = _split_ref(ld["from"])
            d, dp = _split_ref(ld["to"])
            g._links.append(_Link(s, sp, d, dp))
        g.outputs = [str(o) for o in data.get("outputs", [])]
        return g

    def save(self, path: str | os.PathLike) -> None:
        """Write the graph as JSON: ``{"format": "fringescan-graph", "version": 1, ...}``."""
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")

    @classmethod
    def load(cls, path: str | os.PathLike, registry: Registry | None = None) -> Graph:
        """Read a graph written by :meth:`save` (see :meth:`from_dict` for errors)."""
        with open(path, encoding="utf-8") as f:
            try:
                data = json.load(f)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{os.fspath(path)}: not valid JSON ({exc})") from None
        return cls.from_dict(data, registry=registry, where=os.path.basename(os.fspath(path)))

    # --- running ---------------------------------------------------------
    @staticmethod
    def _key(node_cls: type[Node], params: dict, input_hashes: dict[str, str]) -> str:
        relevant = {p.name: params[p.name] for p in node_cls.params if p.affects_result}
        blob = json.dumps([node_cls.type_name, node_cls.version, relevant,
                           sorted(input_hashes.items())], sort_keys=True, default=repr)
        return hashlib.blake2b(blob.encode(), digest_size=20).hexdigest()

    def execute(self, progress: Progress | None = None, cache: ResultCache | None = None,
                overrides: Mapping[str, Mapping[str, Any]] | None = None,
                observer: Any = None) -> dict[str, dict[str, Any]]:
        """Run every node in topological order.

        Parameters
        ----------
        progress : Progress, optional
            Receives ``update(fraction, "node_id: message")``; each node gets an
            equal share of ``[0, 1]`` through a ``SubProgress``. Checked for
            cancellation before each node and by the nodes themselves.
        cache : ResultCache, optional
            Reused results of cacheable nodes whose key is unchanged.
        overrides : {node_id: {param: value}}, optional
            Parameter values for this run only (validated like :meth:`set_param`).
        observer : callable, optional
            ``observer(node_id, item, state, detail)``: each node's state
            (``item`` None; ``"running"``, ``"done"``, ``"cached"``, ``"failed"``
            with the reason) and the per-item states aggregate nodes report
            through :attr:`Node.context` (``item`` e.g. ``"view 3"``).

        Returns
        -------
        dict
            ``{node_id: {port: value}}`` for every node.

        Raises
        ------
        GraphError
            The graph does not validate, or a node failed (``node_id`` set, the
            node's exception chained as ``__cause__``).
        Cancelled
            The reporter asked to stop; nothing is returned.
        ValueError
            An override names an unknown node or parameter or has a bad value.
        """
        problems = self.validate()
        if problems:
            raise GraphError("the graph cannot run: " + "; ".join(problems))
        run_params = {n: copy.deepcopy(e.params) for n, e in self._nodes.items()}
        for node_id, values in (overrides or {}).items():
            if node_id not in self._nodes:
                raise ValueError(f"overrides name node {node_id!r}, which is not in the graph "
                                 f"(nodes: {list(self._nodes)})")
            entry = self._nodes[node_id]
            for name, value in values.items():
                run_params[node_id][name] = self._checked_param(entry, name, value)
        order = self.topological_order()
        feeds = {(k.dst, k.dst_port): (k.src, k.src_port) for k in self._links}
        consumed = {(k.src, k.src_port) for k in self._links}
        progress = ensure_progress(progress)
        results: dict[str, dict[str, Any]] = {}
        hashes: dict[tuple[str, str], str] = {}
        n = len(order)
        for i, node_id in enumerate(order):
            check_cancelled(progress)
            entry = self._nodes[node_id]
            node_cls = entry.cls
            assert node_cls is not None  # validate() guarantees it
            sub = SubProgress(progress, i / n, (i + 1) / n, prefix=f"{node_id}: ")
            inputs = {}
            for port in node_cls.inputs:
                src = feeds.get((node_id, port.name))
                if src is not None:
                    inputs[port.name] = results[src[0]][src[1]]
            key = None
            out = None
            if cache is not None and node_cls.cacheable:
                key = self._key(node_cls, run_params[node_id],
                                {p: hashes[feeds[(node_id, p)]] for p in inputs})
                out = cache.get(key)
            if out is None:
                sub.update(0.0, "running")
                if observer is not None:
                    observer(node_id, None, "running", "")
                try:
                    node = node_cls()
                    node.node_id = node_id
                    node.context = ExecutionContext(cache, self.registry, node_id, observer)
                    out = node.run(inputs, run_params[node_id], sub)
                    if not isinstance(out, Mapping):
                        raise TypeError(f"run() returned {type(out).__name__}, not a dict")
                    out = dict(out)
                    missing = [p.name for p in node_cls.outputs
                               if not p.optional and p.name not in out]
                    extra = set(out) - {p.name for p in node_cls.outputs}
                    if missing or extra:
                        raise KeyError(f"run() returned ports {sorted(out)}; missing {missing}, "
                                       f"undeclared {sorted(extra)}")
                except Cancelled:
                    raise
                except Exception as exc:
                    if observer is not None:
                        observer(node_id, None, "failed", f"{type(exc).__name__}: {exc}")
                    raise GraphError(f"node {node_id!r} ({entry.type}) failed: "
                                     f"{type(exc).__name__}: {exc}", node_id) from exc
                if key is not None:
                    cache.put(key, out)
                sub.update(1.0, "done")
                if observer is not None:
                    observer(node_id, None, "done", "")
            else:
                sub.update(1.0, "cached")
                if observer is not None:
                    observer(node_id, None, "cached", "")
            results[node_id] = out
            if cache is not None:
                for port, value in out.items():
                    if (node_id, port) not in consumed:
                        continue
                    if key is not None:
                        hashes[(node_id, port)] = hashlib.blake2b(
                            f"{key}:{port}".encode(), digest_size=20).hexdigest()
                    else:
                        try:
                            hashes[(node_id, port)] = content_hash(value)
                        except TypeError as exc:
                            raise GraphError(f"node {node_id!r} ({entry.type}): output "
                                             f"{port!r} cannot be cached: {exc}", node_id) from exc
        return results
