"""Writing a run folder: atomic files, the output-folder probe, and emptying one
(:func:`empty_folder`, after :func:`training.runs.overwrite.check_overwritable` allowed it)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np


# --------------------------------------------------------------------------- atomic writes
@contextlib.contextmanager
def atomic_writer(path: str | Path, mode: str = "wb", encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on a clean exit it is flushed,
    synced and renamed over ``path`` (``os.replace``: readers see the old file or the new
    one, never a part). On an exception the temporary file is removed and ``path`` is left as
    it was. ``mode`` is ``"wb"`` or ``"w"`` (text, ``encoding`` default utf-8)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    # os.open with 0o666 lets the umask decide the permissions, as open(path, "w") would.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline="")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then
    ``os.replace``)."""
    with atomic_writer(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    with atomic_writer(path, "w") as f:
        f.write(text)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """``obj`` as indented JSON (strict: NaN and infinity are refused), atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def atomic_write_npz(path: str | Path, **arrays) -> None:
    """``np.savez`` of plain (non-object) arrays, atomically; object arrays are refused, so
    the file always loads with ``allow_pickle=False``."""
    clean = {}
    for key, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.hasobject:
            raise ValueError(f"{Path(path).name}: {key!r} is an object array")
        clean[key] = a
    buf = io.BytesIO()
    np.savez(buf, **clean)
    atomic_write_bytes(path, buf.getvalue())


def check_output_folder(out: Path, what: str) -> None:
    """``out`` is a folder files can be written into, or one that can be created: tried, not
    guessed (permissions, read-only or virtual file systems such as ``/proc``), by creating
    and removing a temporary file in ``out`` or a temporary folder in its nearest existing
    parent. ``ValueError`` naming ``what`` otherwise; nothing is left behind."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{what} {out} exists and is not a folder")
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{what} {out}: {parent} is not a folder")
    try:
        if parent == out:
            fd, probe = tempfile.mkstemp(prefix=".cotransport-probe-", dir=out)
            os.close(fd)
            os.unlink(probe)
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".cotransport-probe-", dir=parent))
    except OSError as exc:
        doing = "write files in" if parent == out else f"create a folder in {parent} for"
        raise ValueError(f"{what} {out}: cannot {doing} it ({exc.strerror or exc})") from None


def empty_folder(out: Path) -> None:
    for path in out.iterdir():
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
