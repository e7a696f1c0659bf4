"""Test-wide settings: no network, deterministic threads, and where the shared data lives."""

import os
import subprocess
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "2")

import pytest  # noqa: E402
import torch  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only shared data folder beside the repo; skips the test where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def fox_subset(tmp_path, shared_data):
    """``fox_subset(names)``: a new folder under ``tmp_path`` linking those photos of shared/data/fox."""
    def link(names: list[str], folder: str = "fox") -> Path:
        out = tmp_path / folder
        out.mkdir()
        for name in names:
            (out / name).symlink_to(shared_data / "fox" / "images" / name)
        return out

    return link


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A tiny random-weights ray model (perturbed so its rays depend on the input), saved as a file."""
    from rayinit.models import RayModel, save_model

    torch.manual_seed(0)
    config = {"name": "tiny_test", "mode": "diffusion", "image_size": 64, "grid": 4,
              "backbone": {"name": "cnn", "feature_dim": 32, "channels": [8, 16, 16]},
              "transformer": {"hidden": 32, "depth": 2, "heads": 2, "mlp_ratio": 2.0, "max_images": 8}}
    model = RayModel(config).eval()
    for p in model.ray_predictor.parameters():
        p.data.add_(0.3 * torch.randn_like(p))
    weights, _ = save_model(model, tmp_path_factory.mktemp("model") / "tiny")
    return weights


@pytest.fixture
def small_disk():
    """A factory of small file systems (tmpfs folders of a given size in bytes, optionally read-only),
    unmounted after the test;
    skips where mounting is not permitted (not root, or no tmpfs)."""
    mounted = []

    def make(size: int, read_only: bool = False) -> Path:
        d = Path(tempfile.mkdtemp(prefix="disk-"))
        options = f"size={size}" + (",ro" if read_only else "")
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(d)],
                             capture_output=True, text=True)
        if out.returncode != 0:
            d.rmdir()
            pytest.skip(f"cannot mount a tmpfs here: {out.stderr.strip() or out.returncode}")
        mounted.append(d)
        return d

    yield make
    for d in mounted:
        subprocess.run(["umount", str(d)], check=True)
        d.rmdir()
