# SPDX-License-Identifier: Apache-2.0
"""The CLI's error contract (issue 11): a user error is one line on stderr naming the file or
argument, exit code 2, no traceback; ``--debug`` (before or after the sub-command) shows the
traceback; a bug keeps its traceback and exits with 1."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import kse
from kse.cli import main
from test_train import make_toy_dataset


def track_csv(path: Path) -> Path:
    rows = ["t,x,y,w0,sx0,sy0,rho0"]
    rows += [f"{i},{2.0 * i},{0.1 * i},1,1.5,2.5,0" for i in range(20)]
    path.write_text("\n".join(rows) + "\n")
    return path


def run_main(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str]]:
    rc = main(list(argv))
    err = capsys.readouterr().err
    return rc, err.splitlines()


def assert_one_line(lines: list[str], *words: str) -> None:
    assert len(lines) == 1, lines
    assert lines[0].startswith("kse ") and ": error: " in lines[0]
    assert "Traceback" not in lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_missing_file_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc, lines = run_main(capsys, "track", str(tmp_path / "nope.csv"), str(tmp_path / "o.csv"))
    assert rc == 2
    assert_one_line(lines, "nope.csv")
    rc, lines = run_main(capsys, "train", str(tmp_path / "nods"), "--out", str(tmp_path / "r"))
    assert rc == 2
    assert_one_line(lines, "nods", "manifest.json")
    rc, lines = run_main(capsys, "export", str(tmp_path / "none.pt"), "--out", "x.pt")
    assert rc == 2
    assert_one_line(lines, "none.pt")


def test_bad_manifest_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    make_toy_dataset(tmp_path / "ds", 4, frames=30)
    mf = tmp_path / "ds" / "manifest.json"
    manifest = json.loads(mf.read_text())
    del manifest["traversals"][1]["split"]
    mf.write_text(json.dumps(manifest))
    rc, lines = run_main(capsys, "train", str(tmp_path / "ds"), "--out", str(tmp_path / "r"))
    assert rc == 2
    assert_one_line(lines, str(mf), "traversals[1].split")
    mf.write_text("{")
    rc, lines = run_main(capsys, "train", str(tmp_path / "ds"), "--out", str(tmp_path / "r"))
    assert rc == 2
    assert_one_line(lines, str(mf), "not valid JSON")


def test_bad_level_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    csv = track_csv(tmp_path / "in.csv")
    out = str(tmp_path / "out.csv")
    rc, lines = run_main(capsys, "track", str(csv), out, "--gating", "chi2", "--level", "1.5")
    assert rc == 2
    assert_one_line(lines, "reject_level", "1.5")
    rc, lines = run_main(capsys, "track", str(csv), out, "--level", "abc")  # argparse's own
    assert rc == 2
    assert_one_line(lines, "--level", "abc")
    assert not Path(out).exists()
    assert main(["track", str(csv), out, "--gating", "chi2", "--level", "0.01"]) == 0


def test_unwritable_output_names_the_path(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    csv = track_csv(tmp_path / "in.csv")
    target = tmp_path / "no" / "such" / "out.csv"
    rc, lines = run_main(capsys, "track", str(csv), str(target))
    assert rc == 2
    assert_one_line(lines, str(target), "No such file or directory")


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture, where: str
) -> None:
    args = ["track", str(tmp_path / "nope.csv"), str(tmp_path / "o.csv")]
    argv = ["--debug", *args] if where == "before" else [*args, "--debug"]
    rc, lines = run_main(capsys, *argv)
    assert rc == 2
    assert lines[0] == "Traceback (most recent call last):"
    assert "FileNotFoundError" in "\n".join(lines)
    assert lines[-1].startswith("kse track: error: ") and "nope.csv" in lines[-1]


def test_numerical_error_is_a_user_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    import kse.cli.track as track

    def boom(args: object) -> int:
        raise kse.NumericalError("covariance: not positive definite")

    monkeypatch.setattr(track, "_run", boom)
    rc, lines = run_main(capsys, "track", "a.csv", "b.csv")
    assert rc == 2
    assert_one_line(lines, "covariance: not positive definite")


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    import kse.cli.track as track

    def bug(args: object) -> int:
        raise KeyError("internal")

    monkeypatch.setattr(track, "_run", bug)
    with pytest.raises(KeyError, match="internal"):
        main(["track", "a.csv", "b.csv"])


def test_exit_codes_through_the_interpreter(tmp_path: Path) -> None:
    def kse_cli(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "kse", *argv], capture_output=True,
                              text=True, timeout=120)  # fmt: skip

    bad = kse_cli("track", str(tmp_path / "nope.csv"), str(tmp_path / "o.csv"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.count("\n") == 1 and "nope.csv" in bad.stderr
    dbg = kse_cli("--debug", "track", str(tmp_path / "nope.csv"), str(tmp_path / "o.csv"))
    assert dbg.returncode == 2 and "Traceback (most recent call last)" in dbg.stderr
    # a bug (here injected into the command) exits 1 with its traceback
    code = (
        "import sys, kse.cli.track as t\n"
        "t._run = lambda args: {}['no such key']\n"
        "from kse.cli import main\n"
        "sys.exit(main(['track', 'a.csv', 'b.csv']))\n"
    )
    crash = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert crash.returncode == 1 and "Traceback" in crash.stderr and "KeyError" in crash.stderr
    # an empty CSV is the user's error, not a crash of the reader
    (tmp_path / "empty.csv").write_text("")
    empty = kse_cli("track", str(tmp_path / "empty.csv"), str(tmp_path / "o.csv"))
    assert empty.returncode == 2 and "empty.csv" in empty.stderr and "Traceback" not in empty.stderr


def test_train_resume_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    make_toy_dataset(tmp_path / "ds", 5, frames=40)
    common = ["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--len", "16",
              "--k", "1", "--point-widths", "8", "--head-widths", "8", "--no-progress"]  # fmt: skip
    rc, lines = run_main(capsys, *common, "--epochs", "2", "--resume", "--threads", "1")
    assert rc == 0
    assert f"--resume: no checkpoint in {tmp_path / 'run'} yet; starting fresh" in lines
    # the progress bar and thread count may change; the number of epochs may not
    rc, lines = run_main(capsys, *common[:-1], "--epochs", "2", "--resume")
    assert rc == 0 and not any("starting fresh" in line for line in lines)
    rc, lines = run_main(capsys, *common, "--epochs", "3", "--resume")
    assert rc == 2
    assert_one_line(lines, "--resume: setting 'epochs' differs: checkpoint 2, now 3")
