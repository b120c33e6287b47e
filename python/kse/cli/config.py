# SPDX-License-Identifier: Apache-2.0
"""``--config FILE``: a command's options from a TOML file of named sections, as hloc's confs
keep a pipeline's settings as data (docs/cli.md, "Config files").

One file may serve several commands: section ``[index]`` holds ``kse index``'s options,
``[localize]`` ``kse localize``'s, and so on. Keys are the long option names without the
leading dashes (``min-inliers`` or ``min_inliers``); values are TOML's types (a flag is
``true`` / ``false``; an option that takes several values is an array). Options given on the
command line win over the file. A key that is not an option of the command, a section that is
no command, or a value of the wrong type is an error naming the file, the section and the key.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["CONFIG_HELP", "apply_config", "config_path"]

CONFIG_HELP = "TOML options file, section [COMMAND]; flags win"


def config_path(argv: list[str]) -> str | None:
    """The FILE of ``--config FILE`` / ``--config=FILE`` in argv (the last one), or None."""
    found = None
    for i, a in enumerate(argv):
        if a == "--config":
            if i + 1 >= len(argv):
                raise ValueError("--config: expected a FILE")
            found = argv[i + 1]
        elif a.startswith("--config="):
            found = a.split("=", 1)[1]
    return found


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """dest -> action of every option of the parser that a config file may set."""
    skip = {"help", "config", "debug"}
    return {
        a.dest: a
        for a in parser._actions  # argparse keeps its actions here; there is no public list
        if a.option_strings and a.dest not in skip and a.dest is not argparse.SUPPRESS
    }


def _convert(where: str, action: argparse.Action, value: Any) -> Any:
    """The value as the option would hold it after parsing its string(s), or ValueError."""
    flag = isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction)
    if flag:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: must be true or false, got {value!r}")
        return value if isinstance(action, argparse._StoreTrueAction) else not value
    many = action.nargs in ("+", "*") or isinstance(action.nargs, int)
    items = value if isinstance(value, list) else [value]
    if not many and isinstance(value, list):
        raise ValueError(f"{where}: takes one value, got a list")
    if isinstance(value, dict) or any(isinstance(v, dict | list) for v in items):
        raise ValueError(f"{where}: must be a number, a string or a boolean, got {value!r}")
    out = []
    for v in items:
        if action.type is not None and not isinstance(v, bool):
            try:
                v = action.type(str(v) if isinstance(v, str) else v)  # type: ignore[operator]
            except (TypeError, ValueError) as e:
                raise ValueError(f"{where}: {e}") from None
        if action.choices is not None and v not in action.choices:
            choices = ", ".join(map(str, action.choices))
            raise ValueError(f"{where}: must be one of {choices}, got {v!r}")
        out.append(v)
    return out if many else out[0]


def apply_config(parser: argparse.ArgumentParser, command: str, path: str, known: set[str]) -> int:
    """Sets the defaults of ``parser`` (kse COMMAND's) from section [command] of the TOML file at
    ``path``; ``known``: the names of all commands (the file's other sections must be among
    them). Returns the number of options set."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"--config: cannot read {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--config {path}: not valid TOML: {e}") from None
    for name, section in data.items():
        if name not in known or not isinstance(section, dict):
            raise ValueError(
                f"--config {path}: [{name}] is not a command's section (one of "
                f"{', '.join(sorted(known))})"
            )
    options = _options(parser)
    values: dict[str, Any] = {}
    for key, value in data.get(command, {}).items():
        dest = key.replace("-", "_")
        where = f"--config {path}: [{command}] {key}"
        if dest not in options:
            raise ValueError(
                f"{where}: not an option of kse {command} (kse {command} --help lists them)"
            )
        values[dest] = _convert(where, options[dest], value)
        options[dest].required = False  # given by the file; a flag on the command line wins
    parser.set_defaults(**values)
    return len(values)
