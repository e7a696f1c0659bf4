"""A video file as the input of a run (rayinit.io.video): frames chosen sharp and spread, in time order;
a damaged video is one line before any work; a whole run on a video of fox frames."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rayinit import cli
from rayinit.io import video

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def test_the_sharpest_frame_of_each_stretch_is_kept_in_time_order(tmp_path):
    """40 frames, all blurred but one candidate per stretch: with 5 frames asked, those 5 come out,
    named after their index, in order."""
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    count, n = 40, 5
    candidates = np.unique(np.linspace(0, count - 1, n * video.CANDIDATES).round().astype(int))
    stretch = np.minimum((np.arange(len(candidates)) * n) // len(candidates), n - 1)
    sharp = {int(candidates[stretch == k][1]) for k in range(n)}  # the second candidate of each stretch
    frames = [texture if i in sharp else cv2.GaussianBlur(texture, (0, 0), 4) for i in range(count)]
    path = _write_video(tmp_path / "clip.mp4", frames)
    assert video.is_video(path) and video.frame_count(path)[0] == count
    records = video.extract_frames(path, n, tmp_path / "frames")
    assert [r["frame"] for r in records] == sorted(sharp)
    assert [r["file"] for r in records] == [f"frame_{i:05d}.jpg" for i in sorted(sharp)]
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [r["file"] for r in records]
    assert records[0]["time_s"] == pytest.approx(min(sharp) / 10.0, abs=1e-3)


def test_a_damaged_video_is_one_line_before_any_work(tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(np.random.default_rng(1).bytes(50_000))
    assert cli.main(["run", str(bad), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"rayinit run: error: cannot read the video {bad}"), err
    assert not (tmp_path / "out").exists()


def test_a_run_on_a_video_of_fox_frames(tmp_path, capsys):
    """Six consecutive fox photos, each held for 3 frames, as a video: ``rayinit run VIDEO --frames 6``
    writes one pose per chosen frame (named frame_NNNNN.jpg, in time order), SfM posing them, and
    report.json lists the frames."""
    if not (SHARED / "fox").is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    names = ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg", "0006.jpg", "0007.jpg"]
    photos = [cv2.imread(str(SHARED / "fox" / "images" / n)) for n in names]
    path = _write_video(tmp_path / "fox.mp4", [p for p in photos for _ in range(3)])
    out = tmp_path / "out"
    code = cli.main(["run", str(path), "-o", str(out), "--frames", "6", "--features", "sift", "-q"])
    capsys.readouterr()
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    chosen = [r["frame"] for r in report["video"]["frames"]]
    assert len(chosen) == 6 and [c // 3 for c in chosen] == list(range(6))  # one frame of each photo
    meta = json.loads((out / "transforms.json").read_text())
    written = [Path(f["file_path"]).name for f in meta["frames"]]
    assert written == sorted(written) and all(n.startswith("frame_") for n in written)
    assert sum(r["source"] == "sfm" for r in report["images"]) >= 5
