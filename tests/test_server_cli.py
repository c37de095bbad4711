"""`python -m server` and `scripts/demo.py` as a user runs them: real processes on free loopback ports."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import pytest

from apivot_client import AuthenticationError, PlannerClient
from planner.manifest import Manifest
from server.__main__ import openapi_yaml

from test_server_common import GOAL, OBJECTS, RANDOM_CHECKPOINT, ROOT, plan_body, png_bytes

SERVER = [sys.executable, "-m", "server"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run(args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120, **kwargs)


def test_serves_with_the_api_key_from_the_environment_and_stops_cleanly():
    port = free_port()
    env = dict(os.environ, APIVOT_API_KEY="env-key")
    process = subprocess.Popen(
        SERVER + ["--checkpoint", f"floor={RANDOM_CHECKPOINT}", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        with PlannerClient(url, api_key="env-key") as client:
            client.wait_ready(timeout=60)
            assert client.planners().default == "floor"
        with PlannerClient(url, api_key="other") as wrong, pytest.raises(AuthenticationError):
            wrong.planners()
        assert httpx.get(url + "/health").status_code == 200
    finally:
        process.terminate()
        _, stderr = process.communicate(timeout=30)
    # uvicorn shuts down gracefully, then re-raises the SIGTERM it caught (status -15), as a signalled process should
    assert process.returncode in (0, -15) and "Traceback" not in stderr, stderr


def test_sigterm_drains_answers_what_is_cut_off_with_json_503_and_exits_by_the_signal(tiny_checkpoint):
    port = free_port()
    process = subprocess.Popen(
        SERVER + ["--checkpoint", str(tiny_checkpoint), "--port", str(port), "--shutdown-grace-s", "1",
                  "--log-level", "warning"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    url = f"http://127.0.0.1:{port}"
    answers = []
    try:
        with PlannerClient(url) as client:
            client.wait_ready(timeout=120)
        calls = [threading.Thread(target=lambda: answers.append(httpx.post(
            url + "/plan", json=plan_body(max_new_tokens=8192, mode="never"), timeout=60))) for _ in range(3)]
        for call in calls:
            call.start()
        while 'apivot_in_flight{planner="tiny-random"} 3.0' not in httpx.get(url + "/metrics").text:
            time.sleep(0.02)
        started = time.monotonic()
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
        stopped_s = time.monotonic() - started
        for call in calls:
            call.join()
    finally:
        process.kill()
    assert [a.status_code for a in answers] == [503] * 3
    assert all(a.json()["error"]["code"] == "shutting_down" and a.headers["retry-after"] == "1" for a in answers)
    # uvicorn re-raises the SIGTERM it caught once drained: status -15 here, 143 in a shell (docs/api.md)
    assert process.returncode == -signal.SIGTERM and "Traceback" not in stderr, stderr
    assert stopped_s < 1 + 3


def test_verify_checkpoints_refuses_a_corrupted_checkpoint_with_status_1(tiny_checkpoint, tmp_path):
    corrupted = shutil.copytree(tiny_checkpoint, tmp_path / "corrupted")
    (corrupted / "f_phi.safetensors").write_bytes((corrupted / "f_phi.safetensors").read_bytes()[:-1] + b"\0")
    result = run(SERVER + ["--checkpoint", str(corrupted), "--port", str(free_port()), "--verify-checkpoints",
                           "--log-level", "warning"])
    assert result.returncode == 1 and "f_phi.safetensors: contents differ" in result.stderr, result.stderr


@pytest.mark.parametrize("key", [" padded ", "kéy"], ids=["whitespace", "non-ascii"])
def test_an_api_key_no_client_could_send_exits_2(key):
    result = run(SERVER + ["--checkpoint", str(RANDOM_CHECKPOINT), "--api-key", key])
    assert result.returncode == 2 and "api_key" in result.stderr and key.strip() not in result.stderr


@pytest.mark.slow
def test_torch_threads_and_a_compiled_decode_step_beside_a_planner_without_a_model(tiny_checkpoint):
    port = free_port()
    process = subprocess.Popen(
        SERVER + ["--checkpoint", str(tiny_checkpoint), "--checkpoint", f"floor={RANDOM_CHECKPOINT}",
                  "--port", str(port), "--torch-threads", "1", "--compile-decode"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        with PlannerClient(f"http://127.0.0.1:{port}") as client:
            client.wait_ready(timeout=300)  # warm-up compiles the step
            plan = client.plan(png_bytes(), GOAL, OBJECTS, max_new_tokens=12)
            assert plan.usage.completion_tokens > 0
            assert client.plan(png_bytes(), GOAL, OBJECTS, planner="floor").planner == "floor"
    finally:
        process.terminate()
        _, stderr = process.communicate(timeout=30)
    assert "decode step compiled and checked" in stderr, stderr


def test_torch_threads_must_be_positive():
    result = run(SERVER + ["--checkpoint", str(RANDOM_CHECKPOINT), "--torch-threads", "0"])
    assert result.returncode == 2 and "torch_threads must be >= 1" in result.stderr


def test_a_folder_without_a_manifest_exits_2_naming_it(tmp_path):
    result = run(SERVER + ["--checkpoint", str(tmp_path), "--port", str(free_port())])
    assert result.returncode == 2 and "no planner.json" in result.stderr and str(tmp_path) in result.stderr


def test_no_checkpoint_is_a_usage_error():
    result = run(SERVER)
    assert result.returncode == 2 and "--checkpoint" in result.stderr


def test_the_same_name_twice_is_refused():
    result = run(SERVER + ["--checkpoint", str(RANDOM_CHECKPOINT), "--checkpoint", str(RANDOM_CHECKPOINT)])
    assert result.returncode == 2 and "given twice" in result.stderr


def test_a_planner_that_fails_to_load_stops_the_server_with_status_1(tmp_path):
    Manifest(name="broken", kind="random", options={"max_actions": 0}).save(tmp_path)
    result = run(SERVER + ["--checkpoint", str(tmp_path), "--port", str(free_port()), "--log-level", "warning"])
    assert result.returncode == 1 and "max_actions" in result.stderr


def test_openapi_command_writes_the_generated_schema(tmp_path):
    out = tmp_path / "openapi.yaml"
    result = run(SERVER + ["openapi", "--out", str(out)])
    assert result.returncode == 0, result.stderr
    assert out.read_text() == openapi_yaml()


def test_demo_prints_the_trace_the_parsed_actions_and_a_closed_loop_table():
    result = run([sys.executable, "scripts/demo.py", "--checkpoint", str(RANDOM_CHECKPOINT), "--timeout", "60",
                  "--episodes", "2"])
    assert result.returncode == 0, result.stderr
    assert "--- trace (random" in result.stdout and "--- parsed actions ---" in result.stdout
    assert "usage:" in result.stdout
    assert "| Contain ID" in result.stdout and "(n=2)" in result.stdout


def test_demo_fails_when_the_server_cannot_start(tmp_path):
    Manifest(name="broken", kind="random", options={"max_actions": 0}).save(tmp_path)
    result = run([sys.executable, "scripts/demo.py", "--checkpoint", str(tmp_path), "--timeout", "60"])
    assert result.returncode == 1 and "server exited" in result.stderr
