"""Node-type discovery through the ``fringescan.nodes`` entry-point group.

A distribution declares, in its packaging metadata::

    [project.entry-points."fringescan.nodes"]
    myplugin = "my_package.nodes:NODES"

The value resolves to a :class:`~fringescan.plugins.graph.Node` subclass, a
list or tuple of them, or a callable returning either. A plugin that fails to
import, declares a node wrongly or reuses a type name is logged on the
``fringescan.plugins`` logger and recorded in :attr:`Registry.errors`; it never
stops the others from loading.
"""

from __future__ import annotations

import functools
import logging
from importlib import metadata
from typing import Any

from fringescan.plugins.graph import Node, PluginError

__all__ = ["GROUP", "Registry", "default_registry", "discover"]

GROUP = "fringescan.nodes"
log = logging.getLogger("fringescan.plugins")


class Registry:
    """Node types by type name, with the problems met while loading plugins.

    Attributes
    ----------
    errors : list of (str, str)
        ``(entry point or origin name, message)`` for every plugin or node
        that was skipped.

    Examples
    --------
    >>> from fringescan.plugins.graph import Node, Port
    >>> from fringescan.plugins.registry import Registry
    >>> class Invert(Node):
    ...     type_name = "doc.invert"
    ...     inputs = (Port("image", "image"),)
    ...     outputs = (Port("image", "image"),)
    ...     def run(self, inputs, params, progress):
    ...         return {"image": -inputs["image"]}
    >>> class Impostor(Invert):
    ...     pass
    >>> reg = Registry()
    >>> reg.register(Invert), reg.register(Impostor)
    (True, False)
    >>> reg.types(), reg.get("doc.invert") is Invert
    (['doc.invert'], True)
    >>> reg.errors[0][1].startswith("duplicate node type 'doc.invert'")
    True
    """

    def __init__(self) -> None:
        self._types: dict[str, type[Node]] = {}
        self._origins: dict[str, str] = {}
        self.errors: list[tuple[str, str]] = []

    def _error(self, origin: str, message: str) -> None:
        log.warning("fringescan plugin %r skipped: %s", origin, message)
        self.errors.append((origin, message))

    def register(self, node_cls: Any, origin: str = "") -> bool:
        """Add a node type; returns False (and records an error) if it is refused.

        Refused: not a :class:`Node` subclass, a declaration that fails
        :meth:`Node.check_declaration`, or a type name already registered.
        """
        origin = origin or getattr(node_cls, "__module__", "") or repr(node_cls)
        if not (isinstance(node_cls, type) and issubclass(node_cls, Node)) or node_cls is Node:
            self._error(origin, f"{node_cls!r} is not a Node subclass")
            return False
        try:
            node_cls.check_declaration()
        except PluginError as exc:
            self._error(origin, str(exc))
            return False
        name = node_cls.type_name
        if name in self._types:
            if self._types[name] is node_cls and self._origins[name] == origin:
                return True  # the same class registered twice from the same place
            self._error(origin, f"duplicate node type {name!r} "
                                f"(already registered by {self._origins[name]!r})")
            return False
        self._types[name] = node_cls
        self._origins[name] = origin
        return True

    def load_entry_point(self, ep: Any) -> int:
        """Load one entry point and register what it provides; returns how many types."""
        name = getattr(ep, "name", repr(ep))
        try:
            obj = ep.load()
            if not (isinstance(obj, type) or isinstance(obj, (list, tuple))) and callable(obj):
                obj = obj()
        except BaseException as exc:  # noqa: BLE001 - even SystemExit/KeyboardInterrupt
            # raised by a plugin's import is that plugin's failure, never the program's
            self._error(name, f"{type(exc).__name__}: {exc}")
            return 0
        items = obj if isinstance(obj, (list, tuple)) else [obj]
        if not items:
            self._error(name, "the entry point provides no node types")
        return sum(self.register(item, origin=name) for item in items)

    def get(self, type_name: str) -> type[Node]:
        """The node class registered as ``type_name`` (KeyError naming the known types)."""
        try:
            return self._types[type_name]
        except KeyError:
            raise KeyError(f"unknown node type {type_name!r}; known: {self.types()}") from None

    def origin(self, type_name: str) -> str:
        """The entry point (or module) that provided ``type_name``."""
        self.get(type_name)
        return self._origins[type_name]

    def types(self) -> list[str]:
        """Registered type names, sorted."""
        return sorted(self._types)

    def __contains__(self, type_name: object) -> bool:
        return type_name in self._types

    def __len__(self) -> int:
        return len(self._types)


def discover(group: str = GROUP) -> Registry:
    """A new :class:`Registry` filled from every entry point of ``group``.

    Examples
    --------
    >>> reg = discover()
    >>> "phase.phase_set" in reg.types()
    True
    """
    reg = Registry()
    try:
        eps = metadata.entry_points(group=group)
    except Exception as exc:  # broken metadata of some distribution
        reg._error(group, f"cannot list entry points: {type(exc).__name__}: {exc}")
        return reg
    # fringescan's own entry points first: a plugin cannot take a built-in type name by
    # sorting earlier (the clash is recorded in errors instead).
    for ep in sorted(eps, key=lambda e: (not e.value.startswith("fringescan."), e.name)):
        reg.load_entry_point(ep)
    return reg


@functools.lru_cache(maxsize=1)
def default_registry() -> Registry:
    """The registry discovered once per process (``default_registry.cache_clear()`` resets)."""
    return discover()
