"""Atomic file writes: every file the library writes goes through :func:`atomic_write`.

The data is written to a temporary file in the target's directory, flushed and ``fsync``-ed,
then renamed over the target with :func:`os.replace` (atomic on POSIX and Windows), and the
directory entry is synced. A failure at any point (an exception while serialising, a full
disk, a file-size limit) removes the temporary file and leaves the old target untouched:
readers see either the complete old file or the complete new one, never a fragment
(issue 16, item 4).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import IO, Any, Literal

__all__ = ["atomic_write", "write_text", "write_bytes", "save_figure"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike[str], mode: Literal["w", "wb"] = "w", encoding: str = "utf-8"
) -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` atomically when the block succeeds.

    Parameters
    ----------
    path : path-like
        The target; its directory must exist.
    mode : {"w", "wb"}
        Text or binary.
    encoding : str
        Text mode only.

    Yields
    ------
    file object
        Write the whole content to it; on a normal exit of the ``with`` block it is flushed,
        synced and renamed to ``path`` (permissions ``0666 & ~umask``, like ``open``). On an
        exception the temporary file is removed and ``path`` is unchanged.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    target = os.path.abspath(os.fspath(path))
    directory = os.path.dirname(target)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(target)}.", suffix=".tmp")
    try:
        kwargs: dict[str, Any] = {"encoding": encoding, "newline": ""} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _sync_dir(directory)


def _sync_dir(directory: str) -> None:
    """``fsync`` the directory so the rename itself is durable (no-op where unsupported)."""
    try:
        dfd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    with atomic_write(path, "w", encoding=encoding) as fh:
        fh.write(text)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def save_figure(fig: Any, path: str | os.PathLike[str], **kwargs: Any) -> str:
    """``fig.savefig`` to ``path`` atomically; returns the path written.

    The format is the path's suffix (as matplotlib infers it); a path without a suffix gets
    ``.png`` appended, like :meth:`matplotlib.figure.Figure.savefig` with its default format.
    """
    target = os.fspath(path)
    fmt = os.path.splitext(target)[1].lstrip(".").lower()
    if not fmt:
        fmt, target = "png", target + ".png"
    with atomic_write(target, "wb") as fh:
        fig.savefig(fh, format=fmt, **kwargs)
    return target
