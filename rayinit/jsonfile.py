"""Reading JSON input files: every way a file can fail to parse becomes one ValueError naming it."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def read_json(path: str | os.PathLike, what: str = "") -> Any:
    """The parsed content of the JSON file ``path``.

    ValueError "<what> <path>: ..." for invalid JSON, bytes that are not UTF-8 and nesting too deep to
    parse (Python's recursion limit); OSError (unreadable file) passes through.
    """
    name = f"{what} {path}" if what else f"{path}"
    text = Path(path).read_bytes()
    try:
        return json.loads(text.decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        raise ValueError(f"{name}: not UTF-8 text (byte {err.start}: {err.reason})") from None
    except ValueError as err:  # JSONDecodeError, or an integer too long to convert
        raise ValueError(f"{name}: invalid JSON ({err})") from None
    except RecursionError:
        raise ValueError(f"{name}: JSON nested too deeply to read") from None


def has_bool(value: Any) -> bool:
    """True if ``value`` is, or a list inside it holds, a JSON true / false (numpy would read it as 1 / 0)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, bool):
            return True
        if isinstance(item, list):
            stack.extend(item)
    return False
