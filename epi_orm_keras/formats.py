"""File formats of an HCI scene folder (PFM, ``parameters.cfg``) and the
project's one atomic write. PFM stores rows bottom to top; arrays here are
always top row first.
"""

from __future__ import annotations

import configparser
import contextlib
import dataclasses
import io
import os
import tempfile
from pathlib import Path

import numpy as np
from .errors import EpiOrmError


class LightFieldError(EpiOrmError, ValueError):
    """Bad input: a missing or malformed file, named in the message."""


def read_pfm(path) -> np.ndarray:
    """A PFM file as float32 (H, W) (``Pf``) or (H, W, 3) (``PF``), top row first.

    Raises:
        LightFieldError: the file is missing, not a PFM, or truncated.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise LightFieldError(f"{path}: PFM file not found") from None
    return parse_pfm(raw, path)


def parse_pfm(raw: bytes, path) -> np.ndarray:
    """:func:`read_pfm` of bytes already read (a zip member); ``path`` names them.

    Raises:
        LightFieldError: not a PFM, or truncated.
    """
    # Header: three whitespace-separated tokens, then exactly one whitespace byte.
    tokens, pos = [], 0
    while len(tokens) < 4 and pos < len(raw):
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < len(raw) and not raw[pos : pos + 1].isspace():
            pos += 1
        if pos > start:
            tokens.append(raw[start:pos])
        if len(tokens) == 1 and tokens[0] not in (b"PF", b"Pf"):
            raise LightFieldError(
                f"{path}: not a PFM file (header starts with {raw[:8]!r}, expected 'PF' or 'Pf')"
            )
    if len(tokens) < 4:
        raise LightFieldError(f"{path}: truncated PFM header ({len(raw)} bytes)")
    magic, width, height, scale = tokens
    try:
        width, height, scale = int(width), int(height), float(scale)
    except ValueError:
        raise LightFieldError(
            f"{path}: malformed PFM header: width={width!r} height={height!r} scale={scale!r}"
        ) from None
    if width <= 0 or height <= 0 or scale == 0:
        raise LightFieldError(f"{path}: invalid PFM header: {width}x{height}, scale {scale}")
    pos += 1  # the single whitespace byte that ends the header
    channels = 3 if magic == b"PF" else 1
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    expected = width * height * channels * 4
    payload = raw[pos : pos + expected]
    if len(payload) < expected:
        raise LightFieldError(
            f"{path}: truncated PFM: {width}x{height}x{channels} needs {expected} data bytes, "
            f"found {len(payload)}"
        )
    data = np.frombuffer(payload, dtype=dtype).reshape(height, width, channels)
    data = data[::-1].astype(np.float32)  # bottom-up on disk; native order in memory
    return data[:, :, 0] if channels == 1 else data


def write_pfm(path, data: np.ndarray, little_endian: bool = True) -> None:
    """Write (H, W) or (H, W, 3) ``data``, top row first, as a float32 PFM, atomically."""
    data = np.asarray(data)
    if data.ndim == 3 and data.shape[2] == 1:
        data = data[:, :, 0]
    if data.ndim == 2:
        magic = b"Pf"
    elif data.ndim == 3 and data.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"write_pfm({path}): expected (H, W) or (H, W, 3), got shape {data.shape}")
    height, width = data.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    header = magic + b"\n%d %d\n%s\n" % (width, height, b"-1" if little_endian else b"1")
    body = np.ascontiguousarray(data[::-1], dtype=dtype).tobytes()
    write_atomic(path, header + body)


def check_output_dir(path, flag: str) -> None:
    """Create ``path`` and check that it takes files, before any work.

    Raises:
        OSError: it is a file, or cannot be created or written (``flag`` named).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OSError(f"{flag} {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise OSError(f"{flag} {path}: cannot write there ({exc.strerror or exc})") from None


def usual_file_mode(path) -> None:
    """Give a file made by ``tempfile.mkstemp`` (mode 0600) the mode a plain
    ``open`` would have given it (0666 less the umask)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def temp_files(path) -> list:
    """The temporary files :func:`atomic_path` makes for ``path`` (left behind
    only by a process that was killed while writing)."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.name}.*.tmp"))


class GuardedFile(io.RawIOBase):
    """A file for h5py's ``fileobj`` driver that never shows HDF5 a failed
    write: HDF5 left holding one (a full disk) crashes the process when its
    objects are freed. The first failure is kept in :attr:`error`, later
    writes are dropped (HDF5 finishes and closes cleanly), and the caller
    raises :attr:`error` once the file is closed, then deletes it."""

    def __init__(self, path):
        super().__init__()
        self.path = Path(path)
        self._file = open(path, "w+b")
        self.error: OSError | None = None

    def readable(self):
        return True

    def writable(self):
        return True

    def seekable(self):
        return True

    def readinto(self, buffer):
        return self._file.readinto(buffer)

    def write(self, data):
        size = memoryview(data).nbytes
        if self.error is None:
            try:
                self._file.write(data)
                return size
            except OSError as exc:
                self.error = exc
        self._file.seek(size, os.SEEK_CUR)           # dropped: the file is discarded
        return size

    def seek(self, offset, whence=os.SEEK_SET):
        return self._file.seek(offset, whence)

    def tell(self):
        return self._file.tell()

    def truncate(self, size=None):
        if self.error is None:
            try:
                return self._file.truncate(size)
            except OSError as exc:
                self.error = exc
        return size

    def flush(self):
        if self.error is None and not self._file.closed:
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                self.error = exc

    def close(self):
        if not self.closed:
            self.flush()
            self._file.close()
        super().close()

    def raise_error(self) -> None:
        """Raise the kept write error as an OSError naming the file."""
        if self.error is not None:
            raise OSError(self.error.errno, self.error.strerror or str(self.error), str(self.path))


@contextlib.contextmanager
def guarded_h5(path, **options):
    """``h5py.File(path, "w")`` through a :class:`GuardedFile`: a write that
    fails (a full disk) raises one OSError once HDF5 has closed the file, never
    an HDF5 crash. ``options``: h5py.File's (``libver``).

    Raises:
        OSError: a write failed (``errno`` ENOSPC on a full disk).
    """
    import h5py

    guard = GuardedFile(path)
    try:
        with h5py.File(guard, "w", **options) as handle:
            yield handle, guard
    finally:
        guard.close()
    guard.raise_error()


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``, flushed and renamed onto it when
    the block succeeds: every file the project writes goes through here, so
    no half-written file ever has the final name.

    Raises:
        OSError: the write failed (naming ``path``); the temporary file is
            removed and an existing ``path`` is unchanged.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        yield Path(tmp)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        usual_file_mode(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, f"{path}: cannot write ({exc.strerror or exc}); an earlier "
                                 "file of that name is unchanged") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def write_atomic(path, payload: bytes) -> None:
    """Write bytes to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(payload)


# ---------------------------------------------------------------- parameters.cfg


@dataclasses.dataclass(frozen=True)
class SceneParameters:
    """An HCI ``parameters.cfg`` (fields optional; mm, focus distance m, disparities px)."""

    scene: str | None = None
    category: str | None = None
    focal_length_mm: float | None = None
    sensor_size_mm: float | None = None
    fstop: float | None = None
    image_resolution_x_px: int | None = None
    image_resolution_y_px: int | None = None
    num_cams_x: int | None = None
    num_cams_y: int | None = None
    baseline_mm: float | None = None
    focus_distance_m: float | None = None
    disp_min: float | None = None
    disp_max: float | None = None
    frustum_disp_min: float | None = None
    frustum_disp_max: float | None = None
    depth_map_scale: float | None = None


def read_parameters(path) -> SceneParameters:
    """Parse an HCI ``parameters.cfg``.

    Raises:
        LightFieldError: the file cannot be parsed or a value has the wrong type.
    """
    path = Path(path)
    # No interpolation: a '%' in a value is text, not a reference to another key.
    parser = configparser.ConfigParser(interpolation=None)
    try:
        with open(path, encoding="utf-8") as handle:
            parser.read_file(handle)
    except FileNotFoundError:
        raise LightFieldError(f"{path}: parameters file not found") from None
    except UnicodeDecodeError as exc:
        raise LightFieldError(f"{path}: not a text file (byte {exc.start} is not UTF-8); "
                              "expected an HCI parameters.cfg") from None
    except configparser.Error as exc:
        raise LightFieldError(f"{path}: cannot parse scene parameters: {exc}") from None
    values = {}
    for section in parser.sections():
        for key, text in parser.items(section):
            values[key] = text.strip()
    fields = {}
    for field in dataclasses.fields(SceneParameters):
        if field.name not in values:
            continue
        text = values[field.name]
        kind = field.type.split(" |")[0]
        try:
            fields[field.name] = {"int": int, "float": float, "str": str}[kind](text)
        except ValueError:
            raise LightFieldError(
                f"{path}: {field.name} = {text!r} is not a valid {kind}"
            ) from None
    params = SceneParameters(**fields)
    problem = parameter_problem(params)
    if problem:
        raise LightFieldError(f"{path}: {problem}")
    return params


POSITIVE_PARAMETERS = ("focal_length_mm", "sensor_size_mm", "fstop", "image_resolution_x_px",
                       "image_resolution_y_px", "num_cams_x", "num_cams_y", "baseline_mm",
                       "focus_distance_m", "depth_map_scale")
"""``parameters.cfg`` values that must be > 0 when present."""


def parameter_problem(params: SceneParameters) -> str | None:
    """What is wrong with a scene's parameters (None: nothing): a number that
    is not finite, a size or length that is not positive, or a disparity range
    whose minimum is not below its maximum."""
    import math

    for field in dataclasses.fields(SceneParameters):
        value = getattr(params, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            return f"{field.name} = {value} is not a finite number"
        if field.name in POSITIVE_PARAMETERS and value is not None and value <= 0:
            return f"{field.name} = {value} must be positive"
    for low, high in (("disp_min", "disp_max"), ("frustum_disp_min", "frustum_disp_max")):
        lo, hi = getattr(params, low), getattr(params, high)
        if lo is not None and hi is not None and not lo < hi:
            return f"{low} = {lo} must be below {high} = {hi}"
    return None
