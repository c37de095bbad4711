"""bench/gpu_8b.py, the prepared GPU check, run as `--dry-run` on the CPU so the script itself is tested: the 8B's
config with narrow widths (the vocabulary, patch and merge sizes and DeepStack kept) and its depth cut."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from planner.random_base import QWEN3_VL_8B

from test_training_common import ROOT


def narrow_8b_config(folder):
    """configs/qwen3-vl-8b/config.json at 1/16 of its widths: same layer counts, vocabulary, rope and vision grid."""
    config = json.loads((QWEN3_VL_8B / "config.json").read_text())
    config["text_config"].update(hidden_size=256, intermediate_size=768, num_attention_heads=4, num_key_value_heads=2,
                                 head_dim=64)
    config["text_config"]["rope_scaling"]["mrope_section"] = [12, 10, 10]  # sums to head_dim / 2
    config["vision_config"].update(hidden_size=64, intermediate_size=128, num_heads=2, out_hidden_size=256)
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(config))
    return folder


@pytest.mark.slow
def test_the_gpu_check_runs_dry_on_the_cpu_and_prints_every_figure(tmp_path):
    config = narrow_8b_config(tmp_path / "narrow-8b")
    result = subprocess.run(
        [sys.executable, "bench/gpu_8b.py", "--dry-run", "--model-config", str(config), "--work", str(tmp_path),
         "--tokens", "8", "--no-compile"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert figures == json.loads((tmp_path / "gpu_8b.json").read_text())
    assert figures["device"] == "cpu" and figures["dry_run"] is True
    assert figures["model"]["text_layers"] == 2 and figures["model"]["vision_layers"] == 4
    assert figures["model"]["vocab_rows"] == 151936
    assert figures["decode_step"] == "eager" and figures["decode_tokens_per_s"] > 0
    assert figures["hbm_bandwidth_tbps"] is None and figures["roofline_ratio"] is None  # no HBM on a CPU
    assert figures["visual_thought_vs_step"] > 0 and figures["visual_thought_ms"] > 0
    for size in (8, 16):  # decoded by the batching engine (its correctness: tests/test_batching.py)
        assert figures[f"batch{size}_decode_tokens_per_s"] > 0 and figures[f"batch{size}_vs_batch1"] > 0
        assert 1 <= figures[f"batch{size}_rows_per_step"] <= size
    assert figures["batch1_decode_tokens_per_s"] > 0
    step = figures["lora_train_step"]
    assert step["sequence"] == 1200 and step["tokens_per_s"] > 0 and step["trainable_parameters"] > 0
    assert step["loss_first"] > 0 and step["peak_rss_gib"] > 0


def test_without_a_gpu_and_without_dry_run_it_says_so():
    result = subprocess.run([sys.executable, "bench/gpu_8b.py"], cwd=ROOT, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 1 and "no CUDA GPU here; --dry-run runs this script" in result.stderr
