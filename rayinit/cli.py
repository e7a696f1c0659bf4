"""The ``rayinit`` command: one sub-command per stage, each defined in its own module."""

from __future__ import annotations

import argparse
import importlib
import sys

# sub-command name -> module exposing ``register(subparsers)``; the parser it adds sets ``func``
COMMANDS = {
    "benchmark": "rayinit.benchmark",
    "convert": "rayinit.convert",
    "demo": "rayinit.demo",
    "run": "rayinit.run",
    "synth": "rayinit.synth",
    "train": "rayinit.train",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rayinit",
        description="Sparse-view camera initialisation: SfM first, ray diffusion where SfM fails; "
        "writes nerfstudio transforms.json and COLMAP models.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"rayinit {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
