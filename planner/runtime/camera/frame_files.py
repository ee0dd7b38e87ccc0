"""Frame files, as the external machine protocol passes frames: save_frame writes a float32 .npy
atomically, so a reader never sees half a frame; load_frame reads .npy (and .tif / .tiff with
tifffile) within camera.frame_read_timeout_s and refuses, with a PlannerError naming the file,
one that is not a regular file, unreadable, pickled, not numbers, not the handshake's dtype or
not the configured shape (docs/camera.md, "Frames on disk").
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from planner.config.camera import CameraParams
from planner.errors import PlannerError


def save_frame(path, frame: np.ndarray) -> Path:
    """Write a (H, W) frame as float32 .npy, atomically (temporary file, fsync, rename)."""
    path = Path(path)
    arr = np.asarray(frame)
    if arr.ndim != 2 or arr.dtype.kind not in "fiu":
        raise PlannerError(f"{path}: a frame must be a 2-D array of temperatures, got {arr.dtype} {arr.shape}")
    if path.suffix.lower() != ".npy":
        raise PlannerError(f"{path}: frames are saved as .npy")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.save(fh, arr.astype(np.float32, copy=False), allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _read_frame_bytes(path: Path, timeout_s: float) -> bytes:
    """The bytes of a frame file, or a PlannerError: not a regular file (a FIFO, a device, a folder:
    opened without blocking and refused at once), or not read within ``timeout_s`` [s]."""
    import stat
    import threading

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise PlannerError(f"{path}: frame file not found") from None
    except OSError as exc:
        raise PlannerError(f"{path}: cannot open the frame ({exc.strerror or exc.__class__.__name__})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
            raise PlannerError(f"{path}: is {kind}, not a frame file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    got: list = []
    # The read runs in a thread (which closes the file) so that a hung one costs the timeout, not the run.
    reader = threading.Thread(target=_read_all, args=(fd, got), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if reader.is_alive() or not got:
        raise PlannerError(f"{path}: frame not read within camera.frame_read_timeout_s = {timeout_s:g} s")
    if isinstance(got[0], OSError):
        raise PlannerError(f"{path}: cannot read the frame ({got[0].strerror or got[0].__class__.__name__})")
    return got[0]


def _read_all(fd: int, out: list) -> None:
    try:
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        out.append(b"".join(chunks))
    except OSError as exc:
        out.append(exc)
    finally:
        os.close(fd)


def load_frame(path, params: CameraParams = CameraParams(), dtype: str | None = None) -> np.ndarray:
    """A frame file (.npy; .tif/.tiff with tifffile) -> (H, W) float32 radiant temperature [K].

    ``dtype``: what the file must hold (the machine's handshake says it, float32 by default): an
    int16 or uint8 frame is counts or a colour map, not kelvin, and was read as kelvin."""
    import io

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".tif", ".tiff"):
        raise PlannerError(f"{path}: unsupported frame format {suffix or '(none)'}; expected .npy or .tiff")
    data = _read_frame_bytes(path, params.frame_read_timeout_s)
    try:
        if suffix == ".npy":
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        else:
            try:
                import tifffile
            except ImportError:
                raise PlannerError(f"{path}: reading .tiff frames needs the tifffile package") from None
            arr = tifffile.imread(io.BytesIO(data))
    except PlannerError:
        raise
    except Exception as exc:  # corrupt or truncated file, pickled object, unreadable
        raise PlannerError(f"{path}: not a readable {suffix} frame ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise PlannerError(f"{path}: frame holds {getattr(arr, 'dtype', type(arr).__name__)}, expected temperatures")
    if dtype is not None and arr.dtype != np.dtype(dtype):
        raise PlannerError(f"{path}: frame holds {arr.dtype}, the machine's handshake says {dtype} (radiant K); "
                           "not read as kelvin")
    shape = (params.height_px, params.width_px)
    if arr.shape != shape:
        raise PlannerError(
            f"{path}: frame is {' x '.join(map(str, arr.shape))} px, expected {shape[0]} x {shape[1]} "
            f"(camera.height_px x camera.width_px)"
        )
    return arr.astype(np.float32, copy=False)
