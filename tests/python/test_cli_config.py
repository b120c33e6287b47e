# SPDX-License-Identifier: Apache-2.0
"""``--config FILE`` (kse.cli.config): a TOML section per command sets its options, flags on the
command line win, and every mistake is one line naming the file, the section and the key; and
docs/cli.md is what scripts/cli_docs.py generates from the parsers today."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kse.cli import COMMANDS, build_parser, main
from kse.cli.config import apply_config, config_path
from kse.cli.reference import markdown

ROOT = Path(__file__).resolve().parents[2]


def _sub(command: str) -> argparse.ArgumentParser:
    top = build_parser(only=command)
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def _parse(command: str, toml: str, tmp_path: Path, *argv: str) -> argparse.Namespace:
    f = tmp_path / "kse.toml"
    f.write_text(toml)
    p = _sub(command)
    apply_config(p, command, str(f), set(COMMANDS))
    return p.parse_args(list(argv))


def test_the_file_sets_options_and_flags_win(tmp_path: Path) -> None:
    toml = (
        '[localize]\nindex = "idx"\nmodel = "m.pt"\nimages = "q"\nout = "o"\n'
        'gating = "gm"\nmin-inliers = 12\nlevel = 0.05\nprior = true\n'
        '[index]\nout = "other"\n'
    )
    a = _parse("localize", toml, tmp_path)  # --index, --model, --out come from the file only
    assert (a.index, a.model, a.images, a.out) == ("idx", "m.pt", "q", "o")
    assert (a.gating, a.min_inliers, a.level, a.prior) == ("gm", 12, 0.05, True)
    b = _parse("localize", toml, tmp_path, "--gating", "none", "--min-inliers", "30")
    assert (b.gating, b.min_inliers, b.level) == ("none", 30, 0.05)
    c = _parse("index", toml, tmp_path, "--images", "refs")
    assert c.out == "other"  # the [index] section, not [localize]'s out


def test_without_the_file_the_defaults_stay(tmp_path: Path) -> None:
    a = _parse("track", "[localize]\ngating = 'gm'\n", tmp_path, "in.csv", "out.csv")
    d = _sub("track").parse_args(["in.csv", "out.csv"])
    assert vars(a) == vars(d)


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[localize]\nmin_inlier = 3\n", r"\[localize\] min_inlier: not an option of kse localize"),
        ("[localise]\nlevel = 0.1\n", r"\[localise\] is not a command's section"),
        ("[localize]\nlevel = 'high'\n", r"\[localize\] level: could not convert"),
        ("[localize]\ngating = 'gate'\n", r"\[localize\] gating: must be one of .*mixture_chi2"),
        ("[localize]\nprior = 1\n", r"\[localize\] prior: must be true or false, got 1"),
        ("[localize]\nlevel = [0.1, 0.2]\n", r"\[localize\] level: takes one value, got a list"),
        ("[localize\nlevel = 0.1\n", r"not valid TOML"),
    ],
)
def test_mistakes_name_the_file_section_and_key(tmp_path: Path, toml: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _parse("localize", toml, tmp_path)


def test_the_command_reads_its_section_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """kse track --config: the [track] section's gating is the run's (its first line says so);
    a flag on the command line wins; a bad key is one line and exit status 2."""
    rows = ["t,x,y,w0,sx0,sy0,rho0"]
    rows += [f"{0.1 * i:.1f},{1.0 * i:.1f},0.0,1,1,1,0" for i in range(40)]
    (tmp_path / "in.csv").write_text("\n".join(rows) + "\n")
    cfg = tmp_path / "kse.toml"
    cfg.write_text('[track]\ngating = "none"\nfilter = "spf"\n')
    args = [str(tmp_path / "in.csv"), str(tmp_path / "out.csv"), "--config", str(cfg)]
    assert main(["track", *args]) == 0
    assert "configuration: spf, no gate" in capsys.readouterr().out
    assert main(["track", *args, "--gating", "chi2"]) == 0
    assert "configuration: spf, chi2 gate at 1 %" in capsys.readouterr().out
    cfg.write_text("[track]\ngate = 'none'\n")
    assert main(["track", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"kse track: error: --config {cfg}: [track] gate: not an option of kse track "
                   "(kse track --help lists them)"]  # fmt: skip
    assert np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1).shape == (40, 11)


def test_config_path_finds_both_spellings() -> None:
    assert config_path(["index", "--config", "a.toml"]) == "a.toml"
    assert config_path(["index", "--config=b.toml", "--out", "x"]) == "b.toml"
    assert config_path(["index", "--out", "x"]) is None
    with pytest.raises(ValueError, match="--config: expected a FILE"):
        config_path(["index", "--config"])


def test_docs_cli_md_is_generated_from_the_parsers() -> None:
    doc = (ROOT / "docs" / "cli.md").read_text()
    assert doc == markdown(), "docs/cli.md is out of date: run python scripts/cli_docs.py"
    for name in COMMANDS:
        assert f"## kse {name}\n" in doc
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "cli_docs.py"), "--check"], check=False
    )
    assert out.returncode == 0
