"""The ``rayinit`` command: one sub-command per stage, each defined in its own module.

Exit codes: 0 done; 1 the work failed (an error of the machine or a library, e.g. a disk error);
2 bad input or usage (one line naming the file or option); 3 ``run`` wrote its outputs but no pose is
supported by the images; 130 interrupted (Ctrl-C, SIGINT); 143 terminated (SIGTERM). Interrupted or
terminated, a command removes its temporary files and partial outputs and leaves existing outputs as they
were (``rayinit.io.atomic``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable

log = logging.getLogger("rayinit")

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


_received: list[int] = []  # the signals that reached the running command


def _terminate(signum, frame) -> None:
    _received.append(signum)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the clean-up short
    raise Terminated


def _signal_exit(prog: str, terminated: bool) -> int:
    """The last line and exit code of a command a signal stopped (the last signal received decides)."""
    terminated = (_received[-1] == signal.SIGTERM) if _received else terminated
    print(f"{prog}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
    return 143 if terminated else 130


def _interrupt(signum, frame) -> None:
    _received.append(signum)
    raise KeyboardInterrupt


def exit_command(prog: str, code: int) -> None:
    """``sys.exit(code)`` for a command's own process (the ``rayinit`` script, the pipelines/ scripts): a
    SIGTERM that arrives while the interpreter shuts down, after ``guarded`` has returned, still ends
    with its one line ``PROG: terminated`` (143)."""
    if threading.current_thread() is threading.main_thread():
        def late(signum, frame) -> None:
            print(f"{prog}: terminated", file=sys.stderr, flush=True)
            os._exit(143)

        signal.signal(signal.SIGTERM, late)
    sys.exit(code)


def entry() -> None:
    """The ``rayinit`` console command: ``main`` in ``exit_command``."""
    command = _command(sys.argv[1:])
    exit_command(f"rayinit {command}" if command else "rayinit", main(sys.argv[1:]))


def _command(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (its first word that is not an option), None for none known."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = _command(argv)
    # one command: import its module alone (``rayinit train`` then needs neither pycolmap nor open3d)
    args = build_parser([first] if first else COMMANDS).parse_args(argv)
    return guarded(f"rayinit {args.command}", lambda: args.func(args))


def guarded(prog: str, work: Callable[[], int | None]) -> int:
    """Run ``work`` as a command named ``prog`` and return its exit code (module docstring): SIGTERM and
    Ctrl-C raise where the program is, so every ``with`` block (work folders, atomic outputs) cleans up,
    and end with one line ``PROG: interrupted`` (130) / ``PROG: terminated`` (143); bad input
    (ValueError, FileNotFoundError, FileExistsError) is one line ``PROG: error: ...`` (2), a failure of the
    work (RuntimeError, another OSError: a disk error, a library's failure) its first line (1). The
    pipelines/ scripts run their ``main`` through it too."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main else None
    # Ctrl-C recorded too: a library call interrupted while converting its arguments (pybind11) turns
    # the KeyboardInterrupt into another error, which must still end as an interruption
    previous_int = signal.signal(signal.SIGINT, _interrupt) if in_main and \
        signal.getsignal(signal.SIGINT) is signal.default_int_handler else None
    _received.clear()
    try:
        code = int(work() or 0)
        return _signal_exit(prog, False) if _received else code  # a command that caught it itself
    except BaseException as err:
        if _received or isinstance(err, (KeyboardInterrupt, Terminated)):
            return _signal_exit(prog, isinstance(err, Terminated))
        if isinstance(err, (ValueError, FileNotFoundError, FileExistsError)):
            print(f"{prog}: error: {err}", file=sys.stderr)
            return 2
        if isinstance(err, (RuntimeError, OSError)):  # the work failed: its first line
            print(f"{prog}: error: {str(err).splitlines()[0] if str(err) else type(err).__name__}",
                  file=sys.stderr)
            return 1
        raise
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
            if previous_int is not None:
                signal.signal(signal.SIGINT, previous_int)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (it may be replaced after set-up)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def setup_logging(quiet: bool = False) -> None:
    """Stage lines of the "rayinit" logger on stderr (idempotent)."""
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("rayinit: %(message)s"))
        log.addHandler(handler)
    log.setLevel(logging.WARNING if quiet else logging.INFO)
    log.propagate = False


if __name__ == "__main__":
    entry()
