"""The curriculum data-parallel: `torchrun --nproc-per-node 2 -m training curriculum` on CPU (gloo) trains with the
global batch and the loss trajectory of one process, and an interrupted run resumes under it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from training.metrics import read_metrics

from test_training_common import ROOT, run_cli, training_data  # noqa: F401 (fixture)

TORCHRUN = [str(Path(sys.executable).with_name("torchrun")), "--standalone", "--nproc-per-node", "2"]
COMPARED = ("loss", "ce_plan", "ce_trace", "l_vis", "grad_norm", "lr")


def write_config(path: Path, base: Path, data: dict[str, Path], *, grad_accum: int = 2) -> Path:
    """Two stages (Stage 1 injects Z_gt, which one process encodes for both), 3 steps each of 2 micro-batches."""
    path.write_text("\n".join([
        'name = "ddp"', f'base_model = "{base}"', 'out = "unused"', "save_every = 1", "torch_threads = 1",
        "[optim]", "lr = 5e-3", "batch_size = 1", f"grad_accum = {grad_accum}", "max_steps = 3",
        "[[stages]]", 'name = "comprehension"', f'data = "{data["always"]}"', "inject_targets = true",
        "[[stages]]", 'name = "generation"', f'data = "{data["always"]}"', "lambda_vis = 5.0",
    ]) + "\n")
    return path


def torchrun(config: Path, out: Path, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(TORCHRUN + ["-m", "training", "curriculum", "--config", str(config), "--out", str(out),
                                        "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kwargs)


def trajectory(out: Path) -> list[dict]:
    return read_metrics(out / "run" / "metrics.jsonl")


def assert_same_trajectory(got: list[dict], expected: list[dict]) -> None:
    assert [(r["stage"], r["step"]) for r in got] == [(r["stage"], r["step"]) for r in expected]
    for g, e in zip(got, expected):
        assert (g["tokens"], g["supervised_tokens"]) == (e["tokens"], e["supervised_tokens"])  # the same batches
        for key in COMPARED:
            if e[key] is None:
                assert g[key] is None
            else:
                assert abs(g[key] - e[key]) <= 1e-5, (g["stage"], g["step"], key, g[key], e[key])


@pytest.fixture(scope="module")
def single_process_run(tiny_checkpoint, training_data, tmp_path_factory):  # noqa: F811
    root = tmp_path_factory.mktemp("ddp")
    config = write_config(root / "ddp.toml", tiny_checkpoint, training_data)
    out = root / "single"
    run_cli("training", "curriculum", "--config", str(config), "--out", str(out), "--no-progress")
    return config, out


@pytest.mark.slow
def test_two_gloo_processes_train_the_single_process_trajectory(single_process_run, tmp_path):
    config, single = single_process_run
    out = tmp_path / "ddp"
    process = torchrun(config, out)
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 0, output
    expected = trajectory(single)
    assert len(expected) == 6 and all(r["tokens"] > 0 for r in expected)
    assert_same_trajectory(trajectory(out), expected)
    # One process wrote the checkpoint, with the weights one process trains.
    ddp_weights = load_file(str(out / "adapter" / "adapter_model.safetensors"))
    single_weights = load_file(str(single / "adapter" / "adapter_model.safetensors"))
    assert ddp_weights.keys() == single_weights.keys()
    for name, tensor in single_weights.items():
        torch.testing.assert_close(ddp_weights[name], tensor, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_an_interrupted_data_parallel_run_resumes_to_the_same_trajectory(single_process_run, tmp_path):
    config, single = single_process_run
    out = tmp_path / "interrupted"
    process = torchrun(config, out, start_new_session=True)
    resume = out / "run" / "stages" / "2-generation.resume"
    deadline = time.monotonic() + 300
    while not (resume.is_dir() and any(p.name.startswith("step-") for p in resume.iterdir())):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[0]
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)  # what a scheduler does to a job: torchrun passes it to its workers
    output, _ = process.communicate(timeout=120)
    assert process.returncode != 0, output
    assert "run again to resume" in output and not (out / "planner.json").exists()
    stopped_at = int(next(resume.iterdir()).name.split("-")[1])
    assert 1 <= stopped_at < 3

    process = torchrun(config, out)
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 0, output
    assert f"resuming after step {stopped_at} of 3" in output
    assert_same_trajectory(trajectory(out), trajectory(single))
    assert json.loads((out / "planner.json").read_text())["adapter"] == "adapter"


@pytest.mark.slow
def test_a_global_batch_the_processes_cannot_share_is_refused(tiny_checkpoint, training_data, tmp_path):  # noqa: F811
    config = write_config(tmp_path / "odd.toml", tiny_checkpoint, training_data, grad_accum=3)
    process = torchrun(config, tmp_path / "odd")
    output, _ = process.communicate(timeout=300)
    assert process.returncode != 0
    assert "optim.grad_accum (3) must be a multiple of the number of processes (2)" in output
    assert not (tmp_path / "odd" / "run").exists()
