"""Frames of a video file as the photos of a run (``rayinit run VIDEO -o OUT --frames N``), read with
OpenCV: the video is cut into N equal stretches and the sharpest of a few frames spread over each stretch
is kept (sharpness: the variance of the Laplacian of the grey frame at 360 px), so the frames are both
spread over the capture and the least blurred near their place. They are written as JPEG (quality 95)
named ``frame_00042.jpg`` after their index in the video, in order, so file-name order is time order.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
CANDIDATES = 4  # frames looked at per frame kept


def is_video(path: str | os.PathLike) -> bool:
    """True for an existing file whose suffix is a video format's (any case)."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def sharpness(bgr: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image scaled to 360 px on its shorter side (higher: sharper)."""
    import cv2

    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    scale = 360 / min(grey.shape)
    if scale < 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def frame_count(video: str | os.PathLike) -> tuple[int, float]:
    """(number of frames, frames per second) of ``video``; ValueError naming the file where OpenCV cannot
    read it or it holds no frame. The count is read frame by frame where the container does not say."""
    import cv2

    capture = cv2.VideoCapture(str(video))
    try:
        if not capture.isOpened():
            raise ValueError(f"cannot read the video {video}: OpenCV does not open it (damaged, or a "
                             "codec its FFmpeg lacks)")
        count, fps = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        if count <= 0:
            count = 0
            while capture.grab():
                count += 1
    finally:
        capture.release()
    if count == 0:
        raise ValueError(f"the video {video} holds no frame")
    return count, fps


def extract_frames(video: str | os.PathLike, n: int, folder: str | os.PathLike) -> list[dict]:
    """The ``n`` frames of the module docstring written into ``folder`` (created); one record per frame:
    ``frame`` (index), ``time_s``, ``sharpness``, ``file``. Fewer where the video has fewer frames."""
    import cv2
    from tqdm import tqdm

    if n < 2:
        raise ValueError(f"--frames must be at least 2, got {n}")
    count, fps = frame_count(video)
    n = min(n, count)
    candidates = np.unique(np.linspace(0, count - 1, min(count, n * CANDIDATES)).round().astype(int))
    stretch = np.minimum((np.arange(len(candidates)) * n) // len(candidates), n - 1)
    wanted = dict(zip(candidates.tolist(), stretch.tolist(), strict=True))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    out: list[dict] = []
    capture = cv2.VideoCapture(str(video))
    try:
        for index in tqdm(range(int(candidates[-1]) + 1), desc="video frames", unit="frame", disable=None,
                          leave=False):
            if not capture.grab():
                break
            if index not in wanted:
                continue
            ok, bgr = capture.retrieve()
            if not ok:
                continue
            k, score = wanted[index], sharpness(bgr)
            if k not in best or score > best[k][0]:
                best[k] = (score, index, bgr)
            if index == max(i for i, s in wanted.items() if s == k):  # the stretch ends: write its best
                out.append(_write(folder, *best.pop(k), fps))
    finally:
        capture.release()
    out += [_write(folder, *best[k], fps) for k in sorted(best)]  # stretches the decoder cut short
    if len(out) < 2:
        raise ValueError(f"the video {video}: fewer than 2 frames could be decoded")
    return sorted(out, key=lambda r: r["frame"])


def _write(folder: Path, score: float, index: int, bgr: np.ndarray, fps: float) -> dict:
    import cv2

    path = folder / f"frame_{index:05d}.jpg"
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"cannot write {path}")
    return {"frame": index, "time_s": round(index / fps, 3) if fps > 0 else None,
            "sharpness": round(score, 2), "file": path.name}
