"""Session locks and protected inputs: one writer at a time, inputs never overwritten.

A command or the window that writes into a session takes its lock
(:func:`session_lock`): a file ``.fringescan.lock`` holding the owner's PID,
host, command and start time, created with ``O_CREAT | O_EXCL`` so exactly one
process wins. A second writer is refused with who holds the lock; a lock whose
process is gone (same host, PID not alive) is stale and taken over. The lock
is advisory: it protects fringescan against itself (two scans into one new
folder, a process during a resume), not against other programs.

:func:`check_output_path` refuses an output path that is one of the session's
inputs (raw frames, the manifest, the calibration, the clouds, the model the
export reads), so no export can overwrite a measurement.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LOCK_NAME", "SessionLocked", "check_output_path", "lock_owner",
           "remove_stray_temporaries", "session_lock"]

LOCK_NAME = ".fringescan.lock"


class SessionLocked(ValueError):
    """Another process writes the session now (the message says which, and how to go on)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def lock_owner(root: str | os.PathLike) -> dict | None:
    """The lock's owner (``pid``, ``host``, ``command``, ``since``) or None when unlocked.

    An unreadable lock file (cut short by a crash) counts as held by an unknown owner
    for 60 s after it was written, then as stale.
    """
    p = Path(root) / LOCK_NAME
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    try:
        owner = json.loads(text)
        if not isinstance(owner, dict):
            raise ValueError
    except ValueError:
        import time

        age = time.time() - p.stat().st_mtime
        return {"pid": -1, "host": "?", "command": "?", "since": "?",
                "stale": age > 60}
    same_host = owner.get("host") == socket.gethostname()
    owner["stale"] = same_host and not _alive(int(owner.get("pid", -1)))
    return owner


@contextlib.contextmanager
def session_lock(root: str | os.PathLike, command: str) -> Iterator[dict]:
    """Hold the session's write lock for the ``with`` block.

    Parameters
    ----------
    root : path
        The session folder (created if missing: a new session is locked before
        its manifest exists, so two scans into one new folder cannot both start).
    command : str
        What writes (``"fringescan scan"``), shown to a refused second writer.

    Raises
    ------
    SessionLocked
        Another live process holds the lock (named, with the way to go on).

    Examples
    --------
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> with session_lock(d, "fringescan doc") as me:
    ...     lock_owner(d)["command"]
    'fringescan doc'
    >>> lock_owner(d) is None
    True
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
          "since": _dt.datetime.now().isoformat(timespec="seconds")}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = lock_owner(root)
            if owner is None:
                continue  # released meanwhile
            if owner.get("stale"):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()  # its process is gone: take the lock over
                continue
            if owner.get("pid") == os.getpid() and owner.get("host") == me["host"]:
                raise SessionLocked(f"{root} is already locked by this process "
                                    f"(`{owner.get('command')}`)") from None
            raise SessionLocked(
                f"the session is being written by `{owner.get('command')}` (pid "
                f"{owner.get('pid')} on {owner.get('host')}, since {owner.get('since')}); "
                f"wait for it to finish, or, if that process is gone, delete {path}") from None
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(me, f)
        break
    else:  # pragma: no cover - three races in a row
        raise SessionLocked(f"could not take the lock {path}; try again")
    try:
        yield me
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def check_output_path(session_root: str | os.PathLike, output: str | os.PathLike,
                      inputs: list | tuple = ()) -> Path:
    """Refuse an output path that would overwrite one of a session's inputs.

    Inputs: anything under a view's ``frames/`` folder, the manifest, the
    calibration, the per-view ``results/``, the lock, and ``inputs`` (e.g. the
    mesh an export reads). Returns the resolved output path.

    Raises
    ------
    ValueError
        Naming the input and where to write instead.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> try:
    ...     check_output_path(d, d / "view_000" / "frames" / "0000_white.png")
    ... except ValueError as exc:
    ...     print(str(exc)[:80])
    refusing to write over the session's raw frames (view_000/frames/0000_white.png)
    """
    root = Path(session_root).resolve()
    out = Path(output).resolve()
    protected = [root / "session.json", root / "calibration.yml", root / LOCK_NAME]
    protected += [Path(p).resolve() for p in inputs]
    what = None
    if out in protected:
        what = f"input {out.name}"
    else:
        try:
            rel = out.relative_to(root)
        except ValueError:
            rel = None
        if rel is not None and len(rel.parts) >= 2 and rel.parts[1] in ("frames", "results") \
                and (rel.parts[0].startswith("view_") or rel.parts[0] == "reference"):
            what = "raw frames" if rel.parts[1] == "frames" else "per-view results"
            what += f" ({rel.as_posix()})"
    if what is not None:
        raise ValueError(f"refusing to write over the session's {what}: choose an output "
                         "outside the session's frames, manifest, calibration and results")
    return out


def remove_stray_temporaries(root: str | os.PathLike) -> list[Path]:
    """Delete the hidden temporaries a killed write left in a session; returns them.

    They are the ``.NAME.*.tmp`` (and calibration ``.NAME.*.yml``) files of
    :func:`~fringescan.processing.session.atomic_write_bytes` and
    ``save_calibration``; a finished write never leaves one, so any found while
    the session's lock is held belong to a dead writer.
    """
    from fringescan.processing.transaction import recover

    root = Path(root)
    out = []
    for journal in list(root.rglob(".fringescan-txn.*.json")):
        recover(journal.parent)  # finish an interrupted commit before anything is written
    for p in list(root.rglob(".*.tmp")) + list(root.glob(".calibration.*.yml")):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            out.append(p)
    return out
