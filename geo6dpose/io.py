"""Small file helpers: atomic writes, PNG and JSON files, file digests; errors name the file.

Every output of the project is written through :func:`atomic_write` (temp file in the same
folder, then ``os.replace``) so a crash never leaves a half-written file behind.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from geo6dpose.errors import DataError


def _read_umask() -> int:
    mask = os.umask(0)  # reading the umask means setting it; restore at once (once, at import:
    os.umask(mask)      # a thread creating a file in between would otherwise get mode 0666)
    return mask


_UMASK = _read_umask()


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", **open_kwargs) -> Iterator[Any]:
    """Open a temporary sibling of ``path`` for writing; rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched. The file gets
    the permissions a plain ``open`` would give it (0666 minus the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_UMASK)
    os.close(fd)
    try:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_folder(folder: str | Path) -> Iterator[Path]:
    """Build a folder in a temporary sibling (yielded) and swap it onto ``folder`` on success.

    An existing ``folder`` is first renamed aside (not deleted in place, which an interrupt could
    leave half done) and removed once the new one is in place; if anything fails before that, it
    is renamed back. So ``folder`` is always absent, the old or the new one, never a mix. The new
    folder gets ``mkdir``'s permissions (0777 minus the umask), not mkdtemp's 0700.
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    tmp.chmod(0o777 & ~_UMASK)
    old = None
    try:
        yield tmp
        if folder.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old.", dir=folder.parent))
            os.replace(folder, old)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            if folder.exists():  # interrupted before the rename aside: drop the empty placeholder
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(old, folder)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


def file_digest(path: str | Path) -> str:
    """The first 16 hex digits of the SHA-256 of a file's bytes (read in 1 MiB chunks).

    The digest that keys caches on a model or mesh file (``meta.json``'s ``model_digest``,
    ``object.json``'s ``mesh_digest``): changing the digest's length re-keys every cache.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def write_png(path: str | Path, image, *, compression: int | None = None) -> Path:
    """Write ``image`` to the PNG ``path`` atomically; returns ``path`` as a Path.

    Args:
        image: ``(HxWx3) uint8`` RGB (stored as PNG's RGB: OpenCV's BGR order is handled here),
            or ``(HxW)`` uint8 / uint16 (masks, gray images, 16-bit depth).
        compression: zlib level 0-9; None = OpenCV's default. The bytes depend on it, so a
            dataset builder that promises byte-identical re-runs fixes it.

    Raises:
        DataError naming ``path``: an array PNG cannot hold as it is (other shapes or dtypes,
        which OpenCV would silently cast to 8 bit), or a failed encode.
    """
    import cv2  # here, not at the top: most users of this module never touch an image

    a = np.ascontiguousarray(image)
    if a.dtype not in (np.uint8, np.uint16) or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or not a.size:
        raise DataError(path, f"cannot write a {a.dtype} array of shape {a.shape} as PNG "
                              f"(expected HxW or HxWx3, uint8 or uint16)")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    ok, png = cv2.imencode(".png", a, [] if compression is None else [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise DataError(path, "cannot encode the image as PNG")
    atomic_write_bytes(path, png.tobytes())
    return Path(path)


def write_json(path: str | Path, obj: Any, indent: int | None = 2) -> None:
    """Write JSON atomically (sorted keys are not imposed: the caller's order is kept)."""
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=indent)
        f.write("\n")


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing or malformed file raises :class:`DataError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(path, f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk type and its CRC, which close every PNG


def read_image(path: str | Path, flags: int | None = None):
    """An image file decoded by OpenCV (``flags`` default ``cv2.IMREAD_UNCHANGED``).

    A missing, truncated or undecodable file raises :class:`DataError` naming it. A PNG is
    checked for its final IEND chunk first: an interrupted copy or download otherwise fails
    inside libpng, which prints its own message to stderr next to ours.
    """
    import cv2  # as in write_png

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except OSError as e:
        raise DataError(path, f"cannot read file: {e.strerror or e}") from None
    if data.startswith(_PNG_SIGNATURE) and data.rfind(_PNG_END) < 0:  # rfind: tools may append bytes after it
        raise DataError(path, f"truncated PNG ({len(data)} bytes, no IEND chunk at the end)")
    im = None
    if data:
        log = cv2.utils.logging
        level = log.getLogLevel()
        log.setLogLevel(log.LOG_LEVEL_SILENT)  # OpenCV's own warnings about the file: ours below names it
        try:
            im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
        finally:
            log.setLogLevel(level)
    if im is None:
        raise DataError(path, "not a readable image (truncated, corrupt or not an image file)")
    return im


def require(mapping: dict, key: str, path: str | Path, where: str = "") -> Any:
    """``mapping[key]`` or a :class:`DataError` naming the file, the entry and the field."""
    try:
        return mapping[key]
    except (KeyError, TypeError):
        loc = f" in {where}" if where else ""
        raise DataError(path, f"missing field '{key}'{loc}") from None
