"""Write files atomically, so a crash or a bad input never leaves a half-written output behind."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import InputError


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early, with a clear message, if ``path`` cannot be created."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{path}: output folder {parent} does not exist.")
    if not os.access(parent, os.W_OK):
        raise InputError(f"{path}: output folder {parent} is not writable.")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a file name.")
    return path


#: errno values that mean "no room for the file": full disk, quota, file-size limit
DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def disk_full(exc: BaseException) -> bool:
    """Is ``exc`` a write that failed for lack of space (also h5py's, which carry errno in the text)?"""
    if not isinstance(exc, OSError):
        return False
    if exc.errno in DISK_FULL_ERRNOS:
        return True
    text = str(exc)
    return any(f"errno = {n}," in text for n in DISK_FULL_ERRNOS) or "No space left on device" in text


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are shared like any written file
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        if disk_full(exc):
            raise InputError(f"{path}: cannot be written: no room on the disk ({exc.strerror or 'no space left'}); "
                             "nothing was written; free some space and rerun.") from None
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write ``text`` to ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
