"""Fixed train / validation splits of a folder of scene folders (``configs/splits/*.json``).

A split file names its ``root`` (relative to the repository root, or absolute) and its ``validation``
scenes (``{"scene", "kind", "masks"}`` each); every other scene folder under ``root`` is a training
scene. Validation scenes are never handed to training code (``Split.train`` leaves them out).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from rayinit.config_files import read_json_config

REPO = Path(__file__).resolve().parents[2]
SPLIT_DIR = REPO / "configs" / "splits"


@dataclass
class Split:
    """``train`` and ``validation`` scene folders (sorted by name / in file order) and each validation
    scene's kind."""

    name: str
    root: Path
    train: list[Path]
    validation: list[Path]
    kinds: dict[str, str]


def resolve_path(path: str | os.PathLike) -> Path:
    """``path`` as given if absolute or existing from the working directory, else from the repository."""
    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO / p


def load_split(split: str | os.PathLike, root: str | os.PathLike | None = None) -> Split:
    """A split file (path, or a name under configs/splits) -> ``Split``; ``root`` overrides the file's.

    FileNotFoundError names the missing split file, root or validation scene folder.
    """
    path, data = read_json_config(split, SPLIT_DIR, "split file")
    base = resolve_path(root if root is not None else data["root"])
    if not base.is_dir():
        raise FileNotFoundError(f"split {path.name}: scene root not found: {base}")
    entries = data.get("validation", [])
    names = [e["scene"] if isinstance(e, dict) else str(e) for e in entries]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: a validation scene is listed twice")
    validation = [base / n for n in names]
    missing = [str(p) for p in validation if not p.is_dir()]
    if missing:
        raise FileNotFoundError(f"split {path.name}: validation scene folder(s) not found: "
                                f"{', '.join(missing)}")
    held = set(names)
    train = sorted(p for p in base.iterdir()
                   if p.is_dir() and p.name not in held and not p.name.startswith("."))
    kinds = {e["scene"]: e.get("kind", "") for e in entries if isinstance(e, dict)}
    return Split(data.get("name", path.stem), base, train, validation, kinds)
