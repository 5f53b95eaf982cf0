"""The output folder: checked before any data is loaded, written atomically, never half there.

Everything goes into a hidden sibling ``.<name>.tmp-<pid>-XXXX`` that is renamed into place at the
end (and removed if anything fails).  While it exists it is registered, so that a signal
handler can delete it (:func:`remove_partial_outputs`); one left by a killed run (SIGKILL) is
removed by the next run into the same folder.  The folder gets the permissions of the umask.

Standard library only (and :mod:`sfs_jax.errors`): the command line checks ``--out`` with it
before JAX is imported.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import OutputPathError

__all__ = [
    "check_output_dir",
    "atomic_output_dir",
    "remove_partial_outputs",
]

#: this process's temporary folders that exist now: a folder being written (→ None: delete it) or
#: the one holding an old folder moved aside for --overwrite (→ where to put it back if missing)
_PARTIAL: dict[Path, Path | None] = {}


def _exists_message(out_dir: Path) -> str:
    return f"output folder {out_dir} exists: pass --overwrite or choose another --out"


def _file_message(out_dir: Path) -> str:
    return f"output path {out_dir} is a file, not a folder (a file is never replaced): choose another --out"


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (the folder that would hold the new ones)."""
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_dir(out_dir, overwrite: bool = False) -> Path:
    """Check that ``out_dir`` can become the output folder, before anything is computed.

    Raises :class:`FileExistsError` when it is a folder that exists (unless ``overwrite``), and
    :class:`~sfs_jax.errors.OutputPathError` when it is a file (a file is never replaced by a
    folder, not even with ``overwrite``) or its parent is a file or not writable.  Each message names the path and the fix.  Returns ``out_dir`` as a Path."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputPathError(_file_message(out_dir))
    if out_dir.is_dir() and not overwrite:
        raise FileExistsError(_exists_message(out_dir))
    base = _nearest_existing(out_dir.parent)
    if not base.is_dir():
        raise OutputPathError(
            f"cannot create output folder {out_dir}: {base} is a file, not a folder; choose another --out"
        )
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputPathError(
            f"cannot create output folder {out_dir}: {base} is not writable; choose another --out or fix its permissions"
        )
    return out_dir


def remove_partial_outputs() -> list[Path]:
    """Delete every temporary output folder of this process that is still there, for a
    SIGINT/SIGTERM handler: an interrupted run leaves no ``.<name>.tmp-*``, and an old folder
    that ``--overwrite`` had moved aside goes back where it was.  Returns the folders deleted."""
    partial = _PARTIAL.copy()  # one step under the GIL: a signal thread may call this mid-write
    for folder, restore in partial.items():
        _PARTIAL.pop(folder, None)
        if restore is not None and not restore.exists() and (folder / restore.name).exists():
            os.rename(folder / restore.name, restore)
        shutil.rmtree(folder, ignore_errors=True)
    return sorted(partial)


def _pid_alive(pid: int) -> bool:
    if os.name != "posix":  # pragma: no cover - os.kill(pid, 0) would end the process on Windows
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_stale(out_dir: Path):
    """Remove ``.<name>.tmp-*`` siblings of ``out_dir`` left by runs that no longer exist."""
    for p in out_dir.parent.glob(f".{out_dir.name}.tmp-*"):
        pid = p.name[len(f".{out_dir.name}.tmp-") :].split("-")[0]
        if p.is_dir() and p not in _PARTIAL and not (pid.isdigit() and _pid_alive(int(pid))):
            shutil.rmtree(p, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output_dir(out_dir, overwrite: bool = False):
    """Yield a temporary sibling folder ``.<name>.tmp-<pid>-XXXX``; on success it becomes ``out_dir``.

    ``out_dir`` is checked first (:func:`check_output_dir`; an existing folder raises
    :class:`FileExistsError` without ``overwrite``, before anything is written, and again at
    the end should one have appeared meanwhile).  With ``overwrite`` the old folder is moved
    aside only once the new one is complete, then deleted.  If the body raises, the temporary
    folder is removed and ``out_dir`` is left as it was."""
    out_dir = check_output_dir(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-{os.getpid()}-", dir=out_dir.parent))
    _PARTIAL[tmp] = None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
        _move_into_place(tmp, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _PARTIAL.pop(tmp, None)


def _move_into_place(tmp: Path, out_dir: Path, overwrite: bool):
    """Rename ``tmp`` to ``out_dir``; an existing ``out_dir`` is moved aside first (overwrite)
    and put back if the rename fails."""
    if not (out_dir.exists() or out_dir.is_symlink()):
        os.rename(tmp, out_dir)
        return
    if not overwrite:
        raise FileExistsError(_exists_message(out_dir))
    if not out_dir.is_dir():
        raise OutputPathError(_file_message(out_dir))
    holder = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
    _PARTIAL[holder] = out_dir
    try:
        os.rename(out_dir, holder / out_dir.name)
        try:
            os.rename(tmp, out_dir)
        except BaseException:
            if not out_dir.exists():  # (remove_partial_outputs may have put it back already)
                os.rename(holder / out_dir.name, out_dir)
            raise
    finally:
        _PARTIAL.pop(holder, None)
        shutil.rmtree(holder, ignore_errors=True)
