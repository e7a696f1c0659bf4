"""Config files under ``configs/``: a JSON path, or a bare name looked up in a config folder."""

from __future__ import annotations

import os
from pathlib import Path

from rayinit.jsonfile import read_json


def read_json_config(spec: str | os.PathLike, folder: Path, what: str) -> tuple[Path, dict]:
    """``spec`` (a JSON file, or a name meaning ``folder/<name>.json``) -> (its path, its parsed content).

    FileNotFoundError "<what> not found: <spec>" (with the path looked at); ValueError on invalid JSON.
    """
    path = Path(spec)
    if not path.suffix and not path.exists():
        path = folder / f"{spec}.json"
    if not path.is_file():
        looked = f" (looked for {path})" if path != Path(spec) else ""
        raise FileNotFoundError(f"{what} not found: {spec}{looked}")
    return path, read_json(path)
