"""The ``rayinit`` command: one sub-command per stage, each defined in its own module.

Exit codes: 0 done; 1 the work failed (an error of the machine or a library, e.g. a disk error);
2 bad input or usage (one line naming the file or option); 130 interrupted (Ctrl-C, SIGINT);
143 terminated (SIGTERM). Interrupted or terminated, a command removes its temporary files and partial
outputs and leaves existing outputs as they were (``rayinit.io.atomic``).
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Iterable

# sub-command name -> module exposing ``register(subparsers)``; the parser it adds sets ``func``
COMMANDS = {
    "benchmark": "rayinit.benchmark",
    "convert": "rayinit.convert",
    "demo": "rayinit.demo",
    "run": "rayinit.run",
    "synth": "rayinit.synth",
    "train": "rayinit.train",
}


def build_parser(commands: Iterable[str] = COMMANDS) -> argparse.ArgumentParser:
    """The parser with the sub-commands ``commands`` (importing only their modules)."""
    parser = argparse.ArgumentParser(
        prog="rayinit",
        description="Sparse-view camera initialisation: SfM first, ray diffusion where SfM fails; "
        "writes nerfstudio transforms.json and COLMAP models.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in commands:
        importlib.import_module(COMMANDS[name]).register(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM, raised where the program is so that clean-up runs as for Ctrl-C."""


def _terminate(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the clean-up short
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = next((a for a in argv if not a.startswith("-")), None)
    # one command: import its module alone (``rayinit train`` then needs neither pycolmap nor open3d)
    args = build_parser([first] if first in COMMANDS else COMMANDS).parse_args(argv)
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main else None
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"rayinit {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rayinit {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"rayinit {args.command}: terminated", file=sys.stderr)
        return 143
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
