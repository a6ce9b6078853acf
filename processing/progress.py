"""Progress reporting and cancellation for long work.

Every long-running function takes ``progress=None`` or an object with
``update(fraction, message)`` and ``cancelled()``. The command line shows a
progress bar, the GUI a progress widget; tests pass a :class:`RecordingProgress`
and assert on what it received.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


class Cancelled(RuntimeError):
    """Raised when the user cancelled a long computation."""


@runtime_checkable
class Progress(Protocol):
    """What a progress reporter provides."""

    def update(self, fraction: float, message: str = "") -> None: ...

    def cancelled(self) -> bool: ...


class NullProgress:
    """A reporter that ignores updates and never cancels."""

    def update(self, fraction: float, message: str = "") -> None:  # noqa: D102
        pass

    def cancelled(self) -> bool:  # noqa: D102
        return False


class RecordingProgress:
    """Keeps every update; cancels after ``cancel_after`` updates if given.

    Examples
    --------
    >>> p = RecordingProgress()
    >>> p.update(0.5, "half")
    >>> p.updates
    [(0.5, 'half')]
    """

    def __init__(self, cancel_after: int | None = None) -> None:
        self.updates: list[tuple[float, str]] = []
        self.cancel_after = cancel_after

    def update(self, fraction: float, message: str = "") -> None:  # noqa: D102
        self.updates.append((float(fraction), message))

    def cancelled(self) -> bool:  # noqa: D102
        return self.cancel_after is not None and len(self.updates) >= self.cancel_after


def ensure_progress(progress: Progress | None) -> Progress:
    """Return ``progress`` or a :class:`NullProgress` when it is ``None``."""
    return NullProgress() if progress is None else progress


def check_cancelled(progress: Progress | None) -> None:
    """Raise :class:`Cancelled` if the reporter asks to stop."""
    if progress is not None and progress.cancelled():
        raise Cancelled("cancelled by the user")


class SubProgress:
    """Maps a child's 0..1 onto ``[start, stop]`` of a parent reporter."""

    def __init__(self, parent: Progress | None, start: float, stop: float, prefix: str = ""):
        self.parent = ensure_progress(parent)
        self.start, self.stop, self.prefix = float(start), float(stop), prefix

    def update(self, fraction: float, message: str = "") -> None:  # noqa: D102
        f = self.start + (self.stop - self.start) * min(max(fraction, 0.0), 1.0)
        self.parent.update(f, (self.prefix + message) if self.prefix else message)

    def cancelled(self) -> bool:  # noqa: D102
        return self.parent.cancelled()
