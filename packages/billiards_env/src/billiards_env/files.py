"""Files a user keeps, written atomically: after any interruption a path holds
either its old complete content or the new complete content, never a part.

:func:`atomic_write` is the one way both packages write such files (reports,
figures, videos, checkpoints); :func:`write_gif` writes videos through it.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np


def atomic_write(path: str | os.PathLike, data: bytes | str | Callable[[Path], object]) -> Path:
    """Write ``data`` to ``path`` atomically and durably; returns the path.

    ``data`` is the content (``str`` is written as UTF-8) or a function that
    writes the file at the path it is given (e.g. ``lambda p: fig.savefig(p)``);
    that temporary path ends in the same suffix as ``path``, so writers that
    choose the format by the extension keep working. The temporary file lives
    in the same directory, is fsynced, then renamed over ``path`` (and the
    directory is fsynced), so a crash leaves the old or the new file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    try:
        if callable(data):
            data(tmp)
        else:
            tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_directory(path.parent)
    return path


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 10) -> None:
    """Write frames to a GIF (or an MP4 when ``path`` ends in .mp4), atomically (imageio)."""
    import imageio.v3 as iio

    path = Path(path)
    frames = np.stack(frames)
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("MP4 needs imageio-ffmpeg: pip install 'billiards-env[video]' (or write a .gif)") from None
        atomic_write(path, lambda tmp: iio.imwrite(tmp, frames, fps=fps, codec="libx264", macro_block_size=1))
        return
    if path.suffix.lower() != ".gif":
        raise ValueError(f"video files end in .gif or .mp4, got {path.name!r}")
    buf = io.BytesIO()
    iio.imwrite(buf, frames, extension=".gif", duration=1000 / fps, loop=0)
    atomic_write(path, buf.getvalue())
