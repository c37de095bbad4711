"""The evaluator's command line: bad settings are exit 2 with a message naming the problem, never a traceback."""

from __future__ import annotations

import socket

import pytest
from typer.testing import CliRunner

from sim_harness.cli import app, load_commands

load_commands()
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "args, message",
    [
        (["eval", "--suite", "containment/nope", "--endpoint", "http://127.0.0.1:9", "--out", "{out}"],
         "unknown suite 'containment/nope'"),
        (["eval", "--suite", "containment/id", "--out", "{out}"], "needs --endpoint URL"),
        (["eval", "--suite", "containment/id", "--harness-planner", "oracle", "--out", "{out}"],
         "unknown harness-side planner 'oracle'"),
        (["eval", "--suite", "containment/id", "--endpoint", "http://127.0.0.1:{port}", "--ready-timeout-s", "0.3",
          "--out", "{out}"], "is not a usable planner server"),
        (["eval", "--suite", "containment/id", "--mode", "sometimes", "--endpoint", "http://x", "--out", "{out}"],
         "adaptive, always, never or oracle"),
        (["expert", "--suite", "containment/id", "--episodes", "0", "--out", "{out}"], "--episodes must be >= 1"),
        (["eval", "--suite", "containment/id", "--option", "novalue", "--harness-planner", "expert", "--out",
          "{out}"], "expected KEY=VALUE"),
        (["report", "{out}", "--out", "{out}/report"], "not a run folder"),
    ],
)
def test_bad_settings_are_named(tmp_path, args, message):
    filled = [a.format(out=tmp_path / "run", port=free_port()) for a in args]
    (tmp_path / "run").mkdir()
    result = invoke(*filled)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output


def test_an_existing_run_is_kept_unless_resumed(tmp_path):
    out = str(tmp_path / "expert")
    first = invoke("expert", "--suite", "containment/id", "--episodes", "1", "--workers", "1", "--out", out,
                   "--no-progress")
    assert first.exit_code == 0, first.output
    assert "expert on containment/id: success 1.000" in first.output
    again = invoke("expert", "--suite", "containment/id", "--episodes", "1", "--out", out, "--no-progress")
    assert again.exit_code == 2 and "pass --resume" in again.output
    resumed = invoke("expert", "--suite", "containment/id", "--episodes", "1", "--out", out, "--resume",
                     "--no-progress")
    assert resumed.exit_code == 0 and "(n=1)" in resumed.output
    other_seed = invoke("expert", "--suite", "containment/id", "--episodes", "1", "--seed", "3", "--out", out,
                        "--resume", "--no-progress")
    assert other_seed.exit_code == 2 and "seed: 0 -> 3" in other_seed.output
