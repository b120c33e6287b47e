# SPDX-License-Identifier: Apache-2.0
"""The ``kse`` command line. Each sub-command lives in ``kse.cli.<name>`` and exposes
``register(subparsers)``; modules are imported lazily so that ``kse --help`` stays fast.

Errors: a user error (a bad argument or file: ValueError, json errors, kse.NumericalError,
FileNotFoundError / PermissionError / IsADirectoryError and any OSError naming a path) prints
one line ``kse COMMAND: error: ...`` on stderr and exits with 2; ``--debug`` (before or after
the sub-command) prints the traceback first. Anything else is a bug: traceback, exit 1.

Warnings: each distinct warning (category and message) is printed once per run, as one line
``kse COMMAND: warning: ...`` on stderr when the command ends (after its progress bars, before
an error line); the warning filters in force (``python -W``, ``PYTHONWARNINGS``) still apply.
``--debug`` keeps Python's own form (file, line and source), printed as the warnings come.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import traceback
import warnings
from collections.abc import Iterator
from typing import NoReturn

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("kse.cli.experiment", "run the whole paper experiment on the built-in simulator"),
    "experiment": ("kse.cli.experiment", "run an experiment from a config file"),
    "simulate": ("kse.cli.simulate", "generate a simulated dataset"),
    "train": ("kse.cli.train", "train KSE-Net on a dataset"),
    "export": ("kse.cli.train", "export a checkpoint to TorchScript or ONNX"),
    "track": ("kse.cli.track", "run a filter over fixes and mixtures (CSV)"),
    "index": ("kse.cli.frontend", "build the reference index from an image folder"),
    "match": ("kse.cli.frontend", "localise query images: fixes + D_kpm dataset"),
    "localize": ("kse.cli.frontend", "images + KSE-Net -> fixes, mixtures, filtered track"),
    "follow": ("kse.cli.follow", "the same, online: image paths in, one NDJSON line per frame"),
    "evaluate": ("kse.cli.evaluate", "is this fix right? confidence scores' AUC-PR, ECE"),
    "doctor": ("kse.cli.doctor", "print versions, thread settings and optional extras"),
}

# commands without --config FILE: experiment and demo take an experiment config of their own
NO_CONFIG = {"experiment", "demo", "doctor"}

EXIT_USER_ERROR = 2
DEBUG_HELP = "tracebacks and raw warnings (bug reports)"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (usage is one --help away)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="kse", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    parser.add_argument("--version", action="store_true", help="print kse's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if only is not None and name == only:
            mod = importlib.import_module(module)
            getattr(mod, "register_" + name)(sub)
            # SUPPRESS: the sub-command's default must not undo a --debug given before it
            sub.choices[name].add_argument(
                "--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP
            )
            if name not in NO_CONFIG:
                from kse.cli.config import CONFIG_HELP

                sub.choices[name].add_argument("--config", metavar="FILE", help=CONFIG_HELP)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _config(parser: argparse.ArgumentParser, command: str, argv: list[str]) -> None:
    """The defaults of kse COMMAND from its --config FILE section (kse.cli.config)."""
    if command in NO_CONFIG:
        return
    from kse.cli.config import apply_config, config_path

    path = config_path(argv)
    if path is not None:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        apply_config(sub.choices[command], command, path, set(COMMANDS))


def _user_error(exc: BaseException) -> str | None:
    """The one-line message of a user error, or None for a bug."""
    from kse._core import NumericalError

    if isinstance(exc, OSError):
        user = isinstance(exc, FileNotFoundError | PermissionError | IsADirectoryError)
        user = user or isinstance(exc, NotADirectoryError | FileExistsError)
        if exc.filename is not None and exc.strerror:
            return f"{exc.filename}: {exc.strerror}"
        return str(exc) if user else None
    if isinstance(exc, ValueError | NumericalError):  # json.JSONDecodeError is a ValueError
        return str(exc) or type(exc).__name__
    return None


@contextlib.contextmanager
def _warnings_as_lines(command: str, debug: bool) -> Iterator[None]:
    """Collect the warnings of the command; print each distinct one (category and message)
    once, as one line, when it ends (module doc). ``debug``: leave warnings as Python shows
    them."""
    if debug:
        yield
        return
    with warnings.catch_warnings(record=True) as caught:
        try:
            yield
        finally:
            seen: set[tuple[type, str]] = set()
            for w in caught:
                text = " ".join(str(w.message).split())
                if (w.category, text) not in seen:
                    seen.add((w.category, text))
                    print(f"kse {command}: warning: {text}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is None and "--version" in argv:
        from kse.cli.doctor import version_line

        print(version_line())
        return 0
    if command not in COMMANDS:
        build_parser().print_help()
        rest = [a for a in argv if a != "--debug"]
        return 0 if command is None and ("-h" in rest or "--help" in rest or not rest) else 2
    parser = build_parser(only=command)
    try:
        _config(parser, command, argv)
    except ValueError as exc:
        print(f"kse {command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error (one line, exit 2)
        return exc.code if isinstance(exc.code, int) else EXIT_USER_ERROR
    try:
        with _warnings_as_lines(command, args.debug):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"kse {command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        msg = _user_error(exc)
        if msg is None:
            raise  # a bug: the traceback, exit 1
        if args.debug:
            traceback.print_exc()
        print(f"kse {command}: error: {' '.join(msg.split())}", file=sys.stderr)
        return EXIT_USER_ERROR
