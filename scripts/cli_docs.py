# SPDX-License-Identifier: Apache-2.0
"""Writes docs/cli.md from kse's argument parsers (kse.cli.reference); --check exits 1 when the
file is out of date."""

from __future__ import annotations

import sys
from pathlib import Path

from kse.cli.reference import markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"

if __name__ == "__main__":
    text = markdown()
    if "--check" in sys.argv[1:]:
        sys.exit(0 if DOC.exists() and DOC.read_text() == text else 1)
    DOC.write_text(text)
    print(f"wrote {DOC}")
