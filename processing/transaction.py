"""Files that belong together, written together: a small write-ahead transaction.

A mesh and its ``mesh.json``, an export and its provenance sidecar, an OBJ
with its MTL and texture: each part alone is written atomically (a temporary
file renamed into place), but a kill between two parts used to leave a new
mesh with the old metadata. A :class:`Transaction` writes every part to a
staged temporary name in its final folder, then records the set in a journal
(``.fringescan-txn.<id>.json``, itself written atomically), renames the parts
into place in a fixed order and removes the journal. A kill

- before the journal exists leaves only staged temporaries (the old files are
  untouched; :func:`recover` removes the strays),
- after it, leaves a journal that :func:`recover` rolls forward (the renames
  that had not happened yet are done), so readers see the whole new set.

Readers call :func:`recover` on the folder before they read (the model
commands do), so a torn set is repaired before anyone sees it.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

__all__ = ["Transaction", "recover"]

_JOURNAL = ".fringescan-txn."
_MARK = ".txn"


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class Transaction:
    """Stage several files and make them appear together.

    Use as a context manager; inside, :meth:`stage` gives the temporary path to
    write each part to (same folder as the final file, same suffix, so writers
    that look at the suffix still work). On a normal exit the parts are
    committed; on an exception they are discarded and the old files stay.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with Transaction(d) as tx:
    ...     _ = tx.stage(d / "mesh.ply").write_bytes(b"ply")
    ...     _ = tx.stage(d / "mesh.json").write_text("{}")
    >>> sorted(p.name for p in d.iterdir())
    ['mesh.json', 'mesh.ply']
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.id = uuid.uuid4().hex[:12]
        self.parts: list[tuple[Path, Path]] = []

    def stage(self, final: str | os.PathLike) -> Path:
        """The temporary path to write ``final`` to (committed with the others)."""
        final = Path(final)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.name}.{self.id}{_MARK}{final.suffix}")
        self.parts.append((tmp, final))
        return tmp

    def commit(self) -> list[Path]:
        """Journal, rename every staged part into place in order, drop the journal."""
        from fringescan.processing.session import atomic_write_text

        missing = [str(t) for t, _ in self.parts if not t.is_file()]
        if missing:
            raise OSError(f"staged files were not written: {missing}")
        for tmp, _ in self.parts:  # the data is on disk before the journal says "done"
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        journal = self.folder / f"{_JOURNAL}{self.id}.json"
        # Paths relative to the journal's folder: a session copied or moved elsewhere is
        # recovered where it is, never by renaming files of the original.
        atomic_write_text(journal, json.dumps(
            {"parts": [[os.path.relpath(t, self.folder), os.path.relpath(f, self.folder)]
                       for t, f in self.parts]}))
        for tmp, final in self.parts:
            os.replace(tmp, final)
        for folder in {f.parent for _, f in self.parts}:
            _fsync_dir(folder)
        journal.unlink()
        return [f for _, f in self.parts]

    def abort(self) -> None:
        """Remove the staged parts; the previous files are untouched."""
        for tmp, _ in self.parts:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> Transaction:
        # An older commit interrupted here is finished first: otherwise a later reader's
        # recover() would roll its parts forward over the files this one writes.
        recover(self.folder)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.commit()
            except OSError as err:
                self.abort()
                raise self._named(err) from err
        else:
            self.abort()
            if isinstance(exc, OSError):
                raise self._named(exc) from exc

    def _named(self, err: OSError) -> OSError:
        """The error with the final file names instead of the staged ones."""
        text = str(err)
        for tmp, final in self.parts:
            text = text.replace(str(tmp), str(final))
        return OSError(err.errno, text.split("] ", 1)[-1] if text.startswith("[Errno") else text)


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def recover(folder: str | os.PathLike) -> list[Path]:
    """Finish every interrupted transaction in ``folder``; remove staged strays.

    Returns the files whose commit was completed here (empty when nothing was
    interrupted). A journal means every part was fully written before the kill,
    so the set is rolled forward; staged parts without a journal belong to a
    transaction that never committed and are deleted (the old files stay).
    """
    folder = Path(folder)
    done: list[Path] = []
    if not folder.is_dir():
        return done
    journaled: set[Path] = set()
    for journal in sorted(folder.glob(f"{_JOURNAL}*.json")):
        try:
            parts = json.loads(journal.read_text(encoding="utf-8"))["parts"]
        except (ValueError, KeyError, OSError):
            journal.unlink()  # cannot be a complete journal (they are written atomically)
            continue
        for tmp, final in parts:
            tmp, final = folder / tmp, folder / final  # relative to the journal's folder
            if not (_inside(tmp, folder) and _inside(final, folder)):
                continue  # an absolute path elsewhere (not written by this version): skip
            journaled.add(tmp)
            if tmp.is_file():
                os.replace(tmp, final)
                done.append(final)
        journal.unlink()
    for stray in folder.rglob(f".*{_MARK}*"):
        if stray not in journaled and stray.is_file():
            stray.unlink()
    return done
