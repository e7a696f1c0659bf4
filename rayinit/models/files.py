"""The model files ``load_model`` reads, found and checked without torch (``check_model`` runs before
any stage, so that a run SfM completes never pays torch's import).

A model is ``x.safetensors`` with its config ``x.json`` beside it, a shipped name under
``rayinit/weights``, or a reference RayDiffusion checkpoint (a folder or ``.pth``).
"""

from __future__ import annotations

from pathlib import Path

from rayinit.jsonfile import read_json

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"


def strip_suffix(path: str | Path) -> Path:
    """A model file's stem: ``x.safetensors`` or ``x.json`` -> ``x``; anything else as is."""
    path = Path(path)
    return path.with_suffix("") if path.suffix in (".safetensors", ".json") else path


def model_info(weights: Path) -> dict:
    """The JSON beside a .safetensors model (its ``config`` checked); FileNotFoundError / ValueError naming
    what is missing or wrong."""
    meta = weights.with_suffix(".json")
    if not weights.is_file():
        raise FileNotFoundError(f"model weights not found: {weights}")
    if not meta.is_file():
        raise FileNotFoundError(f"model config not found: {meta} (written beside the weights by save_model)")
    info = read_json(meta, "model config")
    if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
        raise ValueError(f"{meta}: no 'config' entry; not a rayinit model file")
    return info


def safetensors_path(name_or_path: str | Path) -> Path | None:
    """The .safetensors file ``load_model`` would read for a path or shipped name (None: a reference
    checkpoint); FileNotFoundError for an unknown name."""
    path = Path(name_or_path)
    if path.suffix == ".pth" or path.is_dir():
        return None
    stem = strip_suffix(path)
    weights = stem.with_name(stem.name + ".safetensors")
    if weights.is_file() or len(path.parts) > 1 or path.suffix:
        return weights
    weights = WEIGHTS_DIR / f"{path.name}.safetensors"
    if not weights.is_file():
        shipped = ", ".join(sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors"))) or "none"
        raise FileNotFoundError(
            f"no model named {path.name!r}: {weights} (+ .json) does not exist (shipped models: {shipped}). "
            "Pass the path of a model file (.safetensors + .json) or of a reference RayDiffusion checkpoint "
            "folder (models/co3d_diffusion), or train one (scripts/train_default.sh, rayinit train)"
        )
    return weights


def check_model(name_or_path: str | Path | object = "default") -> None:
    """What ``load_model`` checks, without building the model or reading its tensors (run before any
    stage): the file exists, its config reads and the weights' header parses and fits the file. A model
    object (not a name or path) passes as it is."""
    if not isinstance(name_or_path, (str, Path)):
        return
    weights = safetensors_path(name_or_path)
    if weights is None:
        if not Path(name_or_path).exists():
            raise FileNotFoundError(f"reference checkpoint not found: {name_or_path}")
        return
    from safetensors import safe_open

    model_info(weights)
    try:
        with safe_open(str(weights), "numpy") as f:
            f.keys()
    except Exception as err:  # SafetensorError (or OSError) for damaged files
        raise ValueError(f"{weights}: not a readable .safetensors file ({err})") from None


