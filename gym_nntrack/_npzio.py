"""Checked reading of ``.npz`` files (networks and plants): headers before data.

:func:`read_npz` refuses, with one line naming the file and the array, everything that is not
a plain archive of real arrays (issue 16, item 5):

- a file that is not a zip archive (a ``.npy`` renamed ``.npz``, a truncated or corrupt
  archive, a failed CRC);
- an array whose dtype is not real numbers (complex, object, structured, datetime, bytes;
  text only where the caller allows it, e.g. the network's ``activations``);
- arrays whose declared shapes add up to more than ``max_bytes`` -- the headers are read
  first, so a 2 MB file declaring a 16384 x 16384 array is refused before any allocation;
- an array whose member holds fewer bytes than its header declares (truncated).

The default limit :data:`DEFAULT_MAX_BYTES` (256 MiB; ``nntrack certify --max-input-mb``
raises it) is far above the paper's networks and below the sizes that certification could not
handle anyway (:mod:`gym_nntrack.limits`).
"""

from __future__ import annotations

import math
import os
import zipfile
import zlib
from collections.abc import Collection

import numpy as np

__all__ = ["DEFAULT_MAX_BYTES", "NpzFormatError", "read_npz"]

#: default limit on the total declared size of the arrays of one ``.npz`` file (bytes)
DEFAULT_MAX_BYTES = 256 * 2**20

_REAL_KINDS = "biuf"
#: what zipfile / numpy raise on a corrupt archive (NotImplementedError: an unknown compression
#: method or zip version in a damaged header; RuntimeError: a member marked encrypted)
_READ_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    OSError,
    ValueError,
    EOFError,
    NotImplementedError,
    RuntimeError,
)
_NPY_MAGIC = b"\x93NUMPY"


class NpzFormatError(ValueError):
    """An ``.npz`` file that is not a plain archive of real arrays within the size limit."""


def _header(member: object, label: str) -> tuple[tuple[int, ...], np.dtype]:
    fmt = np.lib.format
    version = fmt.read_magic(member)  # type: ignore[arg-type]
    if version == (1, 0):
        shape, _, dtype = fmt.read_array_header_1_0(member)  # type: ignore[arg-type]
    elif version == (2, 0):
        shape, _, dtype = fmt.read_array_header_2_0(member)  # type: ignore[arg-type]
    else:
        raise NpzFormatError(f"{label}: unsupported .npy format version {version}")
    return tuple(int(s) for s in shape), np.dtype(dtype)


def _dtype_ok(dtype: np.dtype, text: bool) -> bool:
    return dtype.kind in _REAL_KINDS or (text and dtype.kind == "U")


def read_npz(
    path: str | os.PathLike[str],
    what: str,
    max_bytes: int | None = None,
    text_arrays: Collection[str] = (),
) -> dict[str, np.ndarray]:
    """Read every array of the ``.npz`` file ``path`` after checking the headers.

    Parameters
    ----------
    path : path-like
    what : str
        What the file is (``"network"``, ``"plant"``), for the messages.
    max_bytes : int, optional
        Limit on the total declared size; default :data:`DEFAULT_MAX_BYTES`.
    text_arrays : collection of str
        Arrays that may hold text (dtype ``U``).

    Returns
    -------
    dict
        Array name -> array.

    Raises
    ------
    FileNotFoundError
        No such file.
    NpzFormatError
        Any of the cases of the module docstring, as one line naming the file and the array.
    """
    p = os.fspath(path)
    limit = DEFAULT_MAX_BYTES if max_bytes is None else int(max_bytes)
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{what} file not found: {p!r}")
    with open(p, "rb") as fh:
        magic = fh.read(len(_NPY_MAGIC))
    if magic == _NPY_MAGIC:
        raise NpzFormatError(
            f"cannot read {what} file {p!r}: it is a single array (.npy), expected an .npz archive"
        )
    try:
        zf = zipfile.ZipFile(p)
    except _READ_ERRORS as exc:
        raise NpzFormatError(f"cannot read {what} file {p!r}: not an .npz archive ({exc})") from exc
    with zf:
        members = _check_members(zf, p, what, limit, frozenset(text_arrays))
        out: dict[str, np.ndarray] = {}
        for key, info in members.items():
            label = f"{what} file {p!r}, array {key!r}"
            try:
                with zf.open(info) as member:
                    out[key] = np.lib.format.read_array(member, allow_pickle=False)
            except _READ_ERRORS as exc:
                raise NpzFormatError(f"{label}: cannot read it ({exc})") from exc
    return out


def _check_members(
    zf: zipfile.ZipFile, p: str, what: str, limit: int, text: frozenset[str]
) -> dict[str, zipfile.ZipInfo]:
    """Names, dtypes and declared sizes of every member, before reading any data."""
    members: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in zf.infolist():
        name = info.filename
        if not name.endswith(".npy"):
            raise NpzFormatError(f"{what} file {p!r}: member {name!r} is not an .npy array")
        key = name[: -len(".npy")]
        label = f"{what} file {p!r}, array {key!r}"
        if key in members:
            raise NpzFormatError(f"{label}: stored twice")
        try:
            with zf.open(info) as member:
                shape, dtype = _header(member, label)
                offset = member.tell()
        except NpzFormatError:
            raise
        except (*_READ_ERRORS, SyntaxError) as exc:
            raise NpzFormatError(f"{label}: unreadable header ({exc})") from exc
        if not _dtype_ok(dtype, key in text):
            kind = "complex" if dtype.kind == "c" else "not real numbers"
            raise NpzFormatError(f"{label} has dtype {dtype.str} ({kind}); expected real numbers")
        nbytes = math.prod(shape) * dtype.itemsize
        total += nbytes
        if total > limit:
            raise NpzFormatError(
                f"{label} declares shape {shape} ({nbytes:,} bytes): the arrays of the file exceed the "
                f"size limit of {limit:,} bytes (raise it with max_bytes= or nntrack certify --max-input-mb)"
            )
        if info.file_size < offset + nbytes:
            raise NpzFormatError(
                f"{label} is truncated: its header declares {nbytes:,} bytes of data, the member holds "
                f"{max(info.file_size - offset, 0):,}"
            )
        members[key] = info
    return members
