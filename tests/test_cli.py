"""`hf-s4dm`: every sub-command answers a user's mistake in one line with exit code 2; `--version`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import hf_s4dm
from hf_s4dm.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def missing(tmp_path) -> str:
    return str(tmp_path / "nowhere")


# (argv, what the line must say); "{missing}" is a path that does not exist, "{empty}" a folder without a model
MISTAKES = [
    (["collect", "Hoper-v5", "--episodes", "1", "--quiet"], "unknown environment 'Hoper-v5'"),
    (["collect", "Hopper-v5", "--policy", "nobody", "--quiet"], "unknown policy 'nobody'"),
    (["data", "info", "{missing}", "--quiet"], "nowhere"),
    (["data", "build", "hoper-medium", "--quiet"], "hoper-medium"),
    (["data", "table", "hoper-medium", "--quiet"], "hoper-medium"),
    (["demo", "--env", "Hoper-v5"], "unknown environment 'Hoper-v5'"),
    (["demo", "--env", "FetchPush-v4"], "MuJoCo locomotion"),
    (["demo", "--max-steps", "0"], "--max-steps must be at least 1"),
    (["experts", "--env", "Hoper-v5"], "unknown environment 'Hoper-v5'"),
    (["behavior", "--env", "Hoper-v5"], "unknown environment 'Hoper-v5'"),
    (["evaluate", "{missing}", "--no-progress"], "no such checkpoint or run folder"),
    (["evaluate", "{empty}", "--no-progress"], "neither a model folder"),
    (["report", "{missing}", "--out", "{empty}/report"], "no such run folder"),
]


@pytest.mark.parametrize("argv,says", MISTAKES, ids=[" ".join(a[:2]) for a, _ in MISTAKES])
def test_every_subcommand_answers_a_mistake_in_one_line(argv, says, missing, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (tmp_path / "empty").mkdir()
    argv = [a.format(missing=missing, empty=tmp_path / "empty") for a in argv]
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    command = " ".join(argv[:2]) if argv[0] == "data" else argv[0]
    assert err.count("\n") == 1 and err.startswith(f"hf-s4dm {command}: "), err
    assert says in err


def test_the_console_command_prints_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MINARI_DATASETS_PATH=str(tmp_path))
    proc = subprocess.run([sys.executable, "-m", "hf_s4dm.cli", "collect", "Hoper-v5", "--quiet"],
                          capture_output=True, text=True, env=env)  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith("hf-s4dm collect: unknown environment 'Hoper-v5'")


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"hf-s4dm {hf_s4dm.__version__} (transformers ")
