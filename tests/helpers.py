"""Small helpers shared by the tests (tests/ is on sys.path: the rootdir conftest)."""

import hashlib
import pathlib


def tree_hash(root: pathlib.Path) -> str:
    """SHA-256 over the relative path and bytes of every file and folder under ``root``."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes() if p.is_file() else b"<dir>")
    return h.hexdigest()
