# SPDX-License-Identifier: Apache-2.0
"""The ``--help`` layout of the sub-commands: the description's line breaks kept, and each
option's default appended to its help as ``(default: X)``."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["HelpFormatter", "int_at_least"]


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """argparse's help with the description as written and the defaults shown, like
    ``ArgumentDefaultsHelpFormatter`` but only where a default says something: not for
    positionals, flags (False), options without a default (None, an empty list), or a help
    text that already states its default."""

    def __init__(self, prog: str, max_help_position: int = 28, **kw: Any) -> None:
        super().__init__(prog, max_help_position=max_help_position, **kw)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if (
            not action.option_strings
            or d is None
            or d is False
            or d is argparse.SUPPRESS
            or (isinstance(d, list | tuple) and not d)
            or "default" in text
        ):
            return action.help
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def noise_scale_value(value: str) -> int | str:
    """An argparse ``type`` for --noise-scale: a window of W >= 0 fixes, or ``bank`` (the scale
    bank, kse.track.bank)."""
    if value == "bank":
        return value
    return int(int_at_least(0)(value))


def int_at_least(low: int) -> Any:
    """An argparse ``type``: an integer >= ``low`` (argparse names the option in its error)."""

    def parse(value: str) -> int:
        try:
            n = int(value)
        except ValueError:
            n = low - 1
        if n < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value!r}")
        return n

    return parse
