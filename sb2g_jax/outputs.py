"""Output places checked before the work: writable, with room for what will be written.

Light on purpose (no JAX): the ``sb2g`` command checks its ``--out`` before it loads anything, so
that a read-only or full folder is refused in a moment, not after the work (whose result would
then be lost).
"""

from __future__ import annotations

import errno
import os
import pathlib
import shutil
import tempfile


def _existing_ancestor(path: pathlib.Path) -> pathlib.Path:
    path = path.absolute()
    while not path.exists():
        path = path.parent
    return path


def check_writable(folder, need_bytes: int = 0) -> None:
    """Raises ``OSError`` (naming the folder) unless files can be created in ``folder`` (or where it
    would be created) and its file system has ``need_bytes`` free. Creates nothing that stays."""
    folder = pathlib.Path(folder)
    base = _existing_ancestor(folder)
    if not base.is_dir():
        raise NotADirectoryError(f"{folder}: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".sb2g_write_probe_")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OSError(err.errno, f"{folder}: cannot write there ({err.strerror})") from err
    free = shutil.disk_usage(base).free
    if free < need_bytes:
        raise OSError(errno.ENOSPC, f"{folder}: {free / 2**20:.0f} MiB free, the outputs need about "
                                    f"{need_bytes / 2**20:.0f} MiB")


__all__ = ["check_writable"]
