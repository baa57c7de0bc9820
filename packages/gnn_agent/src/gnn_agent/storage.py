"""The agent package's stored files: everything goes through :func:`atomic_write`
(billiards_env's), so a report, figure, video or checkpoint is either the old
complete file or the new one after any interruption.

Checkpoints and exported policies are one atomic unit: their tensor files are
named by their content's hash and never overwritten, and the JSON that names
them is replaced in one rename. A JSON on disk therefore always points at
complete tensor files; the files it no longer names are removed after it.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

from billiards_env.files import atomic_write, write_gif

#: names of checkpoints, exported models and policies: no path separators, no hidden files
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
_HASH_LEN = 16


def check_name(name: object, what: str = "name") -> str:
    """``name`` if it is a plain file name stem (letters, digits, ``_ . -``, not starting with a dot)."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise ValueError(f"{what} must be letters, digits, '_', '.' or '-' (not starting with '.' and without "
                         f"'..' or '/'), got {name!r}")
    return name


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_blob(directory: Path, stem: str, suffix: str, data: bytes) -> tuple[str, str]:
    """Store ``data`` as ``STEM-HASH SUFFIX`` in ``directory`` (atomically, once); -> (file name, sha256)."""
    sha = sha256_bytes(data)
    name = f"{stem}-{sha[:_HASH_LEN]}{suffix}"
    path = directory / name
    if not (path.is_file() and sha256_file(path) == sha):
        atomic_write(path, data)
    return name, sha


def remove_stale_blobs(directory: Path, stem: str, keep: set[str]) -> None:
    """Remove the ``STEM-HASH.*`` files of ``directory`` that are not in ``keep``, and the
    temporary files of such blobs that a killed process left."""
    blob = re.escape(stem) + rf"-[0-9a-f]{{{_HASH_LEN}}}\..+"
    pattern, leftover = re.compile(blob), re.compile(rf"\.{blob}\.(\d+)\.tmp.*")
    for path in directory.iterdir():
        tmp = leftover.fullmatch(path.name)
        if (pattern.fullmatch(path.name) and path.name not in keep) or (tmp and int(tmp.group(1)) != os.getpid()):
            path.unlink(missing_ok=True)


def save_figure(fig, path: str | os.PathLike, dpi: int = 90) -> Path:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi))
    finally:
        plt.close(fig)


def write_json(path: str | os.PathLike, data: object) -> Path:
    import json

    return atomic_write(path, json.dumps(data, indent=1))


__all__ = ["atomic_write", "check_name", "remove_stale_blobs", "save_figure", "sha256_file", "write_blob",
           "write_gif", "write_json"]
