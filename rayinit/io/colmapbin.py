"""Structure checks of COLMAP binary models before pycolmap reads them.

pycolmap trusts the counts stored in the files: a truncated or corrupt ``points3D.bin`` can make it
reserve gigabytes for records that are not there. ``check_binary_model`` walks every file with the
record layouts of COLMAP 3.12+ (cameras, images, points3D, rigs, frames), comparing each count and
length with the bytes left, so a damaged model is refused with one line before it is read.
"""

from __future__ import annotations

import functools
import struct
from pathlib import Path

import pycolmap


@functools.cache
def _num_params() -> dict[int, int]:
    """Camera model id -> number of parameters, from pycolmap's own models."""
    out = {}
    for model in pycolmap.CameraModelId.__members__.values():
        if model != pycolmap.CameraModelId.INVALID:
            out[int(model)] = len(pycolmap.Camera.create_from_model_id(0, model, 1.0, 1, 1).params)
    return out


class _Reader:
    """Bounds-checked little-endian reads of one file held in memory."""

    def __init__(self, path: Path) -> None:
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def fail(self, what: str) -> ValueError:
        return ValueError(f"{self.path}: corrupt or truncated COLMAP file ({what} at byte {self.pos} of "
                          f"{len(self.data)})")

    def skip(self, n: int, what: str) -> None:
        if n > len(self.data) - self.pos:
            raise self.fail(f"{what} needs {n} bytes")
        self.pos += n

    def read(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        start = self.pos
        self.skip(size, what)
        return struct.unpack_from("<" + fmt, self.data, start)

    def count(self, fmt: str, min_record: int, what: str) -> int:
        (n,) = self.read(fmt, f"number of {what}")
        if n * min_record > len(self.data) - self.pos:
            raise self.fail(f"{n} {what} cannot fit in the bytes left")
        return n

    def name(self) -> None:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self.fail("image name without its terminating zero byte")
        self.pos = end + 1

    def done(self) -> None:
        if self.pos != len(self.data):
            raise self.fail(f"{len(self.data) - self.pos} bytes after the last record")


def _cameras(r: _Reader) -> None:
    params = _num_params()
    for _ in range(r.count("Q", 24, "cameras")):
        _, model, _, _ = r.read("IiQQ", "camera")
        if model not in params:
            raise r.fail(f"unknown camera model id {model}")
        r.skip(8 * params[model], "camera parameters")


def _images(r: _Reader) -> None:
    for _ in range(r.count("Q", 73, "images")):
        r.read("I7dI", "image pose")
        r.name()
        r.skip(24 * r.count("Q", 24, "image points"), "image points")


def _points3d(r: _Reader) -> None:
    for _ in range(r.count("Q", 51, "points")):
        r.read("Q3d3Bd", "point")
        r.skip(8 * r.count("Q", 8, "track elements"), "track")


def _rigs(r: _Reader) -> None:
    for _ in range(r.count("Q", 8, "rigs")):
        _, sensors = r.read("II", "rig")
        if sensors:
            r.read("iI", "reference sensor")
        for _ in range(max(sensors - 1, 0)):
            (has_pose,) = r.read("iIB", "sensor")[2:]
            r.skip(56 * bool(has_pose), "sensor pose")


def _frames(r: _Reader) -> None:
    for _ in range(r.count("Q", 68, "frames")):
        r.read("II7d", "frame")
        r.skip(16 * r.count("I", 16, "frame data ids"), "frame data ids")


_FILES = {"cameras.bin": _cameras, "images.bin": _images, "points3D.bin": _points3d, "rigs.bin": _rigs,
          "frames.bin": _frames}


def check_binary_model(folder: str | Path) -> None:
    """ValueError naming the file and byte where a binary model in ``folder`` is truncated or corrupt;
    files that are absent are left to pycolmap (it names what it misses)."""
    for name, walk in _FILES.items():
        path = Path(folder) / name
        if path.is_file():
            reader = _Reader(path)
            walk(reader)
            reader.done()
