"""planner.tiny builds real, loadable Qwen3-VL checkpoints offline; planner.modeling loads them."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from planner.grammar import VT_END, VT_PAD, VT_START, visual_thought_span
from planner.manifest import Manifest
from planner.modeling import (
    ImageTextProcessor,
    add_visual_thought_tokens,
    load_planner_model,
    load_processor,
    visual_thought_token_ids,
)
from planner.tiny import (
    CHAT_TEMPLATE,
    QWEN_SPECIAL_TOKENS,
    QWEN_THINK_TOKENS,
    TinySpec,
    build_model_config,
    build_tiny_checkpoint,
    default_corpus,
    train_tokenizer,
)

REPO = Path(__file__).resolve().parent.parent
COMMITTED = REPO / "checkpoints" / "tiny-random"


def _files_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _image(h=256, w=256, seed=0) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))


def test_checkpoint_layout_and_manifest(tiny_checkpoint):
    manifest = Manifest.load(tiny_checkpoint)
    assert manifest.kind == "model" and manifest.base_model == "base"
    assert manifest.num_latent_tokens == 16 and manifest.prompt_style == "apivot"
    assert "untrained" in manifest.notes.lower() and "random weights" in manifest.notes.lower()
    base = tiny_checkpoint / "base"
    for name in ["config.json", "model.safetensors", "generation_config.json", "tokenizer.json",
                 "tokenizer_config.json", "preprocessor_config.json", "chat_template.jinja"]:
        assert (base / name).is_file(), name
    assert (tiny_checkpoint / manifest.projection_head).is_file()
    assert not list(tiny_checkpoint.parent.glob(".*tmp*")), "temporary build folder left behind"


def test_committed_default_is_what_the_builder_makes(tmp_path):
    """checkpoints/tiny-random is reproducible, byte for byte, from the script and the committed config."""
    rebuilt = build_tiny_checkpoint(tmp_path / "tiny-random", seed=0)
    assert _files_digest(rebuilt) == _files_digest(COMMITTED)
    size = sum(p.stat().st_size for p in COMMITTED.rglob("*") if p.is_file())
    assert size < 4 * 2**20, f"committed default grew to {size} bytes"


def test_refuses_to_overwrite_without_permission(tiny_checkpoint, tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    with pytest.raises(FileExistsError):
        build_tiny_checkpoint(out)


def test_cli_builds_a_checkpoint(tmp_path, capsys):
    from planner.tiny import main

    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as done:
        main(["--out", str(out), "--seed", "1"])
    assert done.value.code == 0
    assert Manifest.load(out).name == "tiny-random"
    with pytest.raises(SystemExit) as again:
        main(["--out", str(out)])
    assert again.value.code == 2 and "already exists" in capsys.readouterr().err


def test_tokenizer_from_reuses_a_bases_tokenizer_under_another_architecture(tmp_path, capsys):
    """An architecture experiment changes the model, not the token ids: --tokenizer-from copies the shipped base's."""
    import json

    from planner.tiny import main

    shipped = REPO / "checkpoints" / "tiny-base" / "base"
    config = json.loads((REPO / "configs" / "tiny" / "model.json").read_text())
    config["vision_config"]["hidden_size"] = 96
    (tmp_path / "wide.json").write_text(json.dumps(config))
    with pytest.raises(SystemExit) as done:
        main(["--out", str(tmp_path / "wide"), "--config", str(tmp_path / "wide.json"),
              "--tokenizer-from", str(shipped)])
    assert done.value.code == 0
    base = tmp_path / "wide" / "base"
    assert (base / "tokenizer.json").read_bytes() == (shipped / "tokenizer.json").read_bytes()
    built, ours = json.loads((base / "config.json").read_text()), json.loads((shipped / "config.json").read_text())
    assert built["vision_config"]["hidden_size"] == 96 and ours["vision_config"]["hidden_size"] == 64
    assert built["text_config"]["vocab_size"] == ours["text_config"]["vocab_size"]
    assert built["image_token_id"] == ours["image_token_id"]
    with pytest.raises(SystemExit) as missing:
        main(["--out", str(tmp_path / "none"), "--tokenizer-from", str(tmp_path / "nowhere")])
    assert missing.value.code == 2 and "nowhere" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_tokenizer_has_qwen_and_visual_thought_tokens_as_single_ids():
    tokenizer = train_tokenizer(default_corpus(20), 600)
    for token in QWEN_SPECIAL_TOKENS + QWEN_THINK_TOKENS + (VT_START, VT_PAD, VT_END):
        ids = tokenizer(token, add_special_tokens=False)["input_ids"]
        assert len(ids) == 1 and tokenizer.convert_ids_to_tokens(ids[0]) == token
    ids = visual_thought_token_ids(tokenizer)
    assert ids.start < ids.pad < ids.end == len(tokenizer) - 1  # appended after the BPE vocabulary, as in Qwen
    trace = "<think>Step 1: pick tomato_1 [12, 980]. " + visual_thought_span(16) + "</think><answer>\nopen(x)\n</answer>"
    encoded = tokenizer(trace, add_special_tokens=False)["input_ids"]
    assert encoded.count(ids.pad) == 16
    assert tokenizer.decode(encoded, skip_special_tokens=False) == trace
    without = train_tokenizer(["some text", "more text"], 300, visual_thought_tokens=None)
    assert VT_START not in without.get_vocab()


def test_an_object_name_is_one_token_wherever_it_appears():
    """The held object's name in a fact, the object list and an action is the same single token, so copying it is
    one lookup; under Qwen's own split it is ` bowl` `_` `2` in the list and `(bowl` `_` `2` in the action."""
    tokenizer = train_tokenizer(default_corpus(40), 1200)
    name = "braiser_2"
    (name_id,) = tokenizer(name, add_special_tokens=False)["input_ids"]
    for text in (f"- {name} is held", f"{name}: [802, 849]", f"pick({name})", f"place({name}, shelf_2, 512, 430)"):
        ids = tokenizer(text, add_special_tokens=False)["input_ids"]
        assert name_id in ids, (text, tokenizer.convert_ids_to_tokens(ids))
        assert tokenizer.decode(ids) == text
    # a word that only starts like a name keeps Qwen's split (its leading space joins it; digits stay single)
    assert tokenizer.convert_ids_to_tokens(tokenizer(" braiser 12", add_special_tokens=False)["input_ids"])[-2:] == ["1", "2"]


def test_tokenizer_trains_on_any_corpus():
    corpus = ["pick(zucchini_7) then place(zucchini_7, braiser_2, 10, 20)"] * 50
    tokenizer = train_tokenizer(corpus, 400)
    assert len(tokenizer("pick(zucchini_7)", add_special_tokens=False)["input_ids"]) <= 6


def test_chat_template_renders_a_qwen3vl_user_turn(tiny_checkpoint):
    processor = load_processor(str(tiny_checkpoint / "base"))
    assert isinstance(processor, ImageTextProcessor) and processor.chat_template == CHAT_TEMPLATE
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Plan it."}]}]
    rendered = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
    assert rendered == (
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Plan it.<|im_end|>\n<|im_start|>assistant\n"
    )


def test_processor_gives_vt_tokens_text_type_and_a_fixed_image_grid(tiny_checkpoint):
    processor = load_processor(str(tiny_checkpoint / "base"))
    text = "Step 1: look. " + visual_thought_span(16)
    messages = [{"role": "user", "content": [{"type": "image", "image": _image(512, 512)}, {"type": "text", "text": text}]}]
    batch = processor.apply_chat_template(
        messages, add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt"
    )
    assert batch["image_grid_thw"].tolist() == [[1, 16, 16]]  # 256 x 256 -> 16 x 16 patches -> 8 x 8 image tokens
    ids, types = batch["input_ids"][0], batch["mm_token_type_ids"][0]
    tokenizer = processor.tokenizer
    vt = visual_thought_token_ids(tokenizer)
    image_pad = tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert int((ids == image_pad).sum()) == 64 and bool((types[ids == image_pad] == 1).all())
    vt_mask = (ids == vt.start) | (ids == vt.pad) | (ids == vt.end)
    assert int(vt_mask.sum()) == 18 and bool((types[vt_mask] == 0).all())


def test_load_planner_model(tiny_checkpoint):
    bundle = load_planner_model(tiny_checkpoint)
    model, tokenizer = bundle.model, bundle.tokenizer
    assert type(model).__name__ == "Qwen3VLForConditionalGeneration" and not model.training
    assert bundle.device.type == "cpu" and bundle.dtype == torch.float32
    assert bundle.num_latent_tokens == 16 and bundle.f_phi is not None
    assert bundle.visual_thought_ids == visual_thought_token_ids(tokenizer)
    assert tokenizer.convert_tokens_to_ids("<|im_end|>") in bundle.stop_ids
    assert bundle.think_close_id == tokenizer.convert_tokens_to_ids("</think>")
    assert model.config.text_config.vocab_size > len(tokenizer)  # spare rows, as the 8B has
    # the random vt rows were initialised from vision_start / vision_end / the mean, not left as noise
    embed = model.get_input_embeddings().weight
    vt = bundle.visual_thought_ids
    assert torch.equal(embed[vt.start], embed[model.config.vision_start_token_id])
    assert torch.equal(embed[vt.end], embed[model.config.vision_end_token_id])
    assert torch.allclose(embed[vt.pad], embed[: vt.start].mean(0), atol=1e-6)


def test_adding_missing_vt_tokens_uses_unused_rows_and_initialises_them(tiny_checkpoint):
    spec = TinySpec.load()
    tokenizer = train_tokenizer(default_corpus(20), 500, visual_thought_tokens=None)
    from transformers import Qwen3VLForConditionalGeneration

    model = Qwen3VLForConditionalGeneration(build_model_config(spec, tokenizer)).eval()
    rows, known = model.get_input_embeddings().weight.shape[0], len(tokenizer)
    before = model.get_input_embeddings().weight.clone()
    ids = add_visual_thought_tokens(model, tokenizer)
    assert (ids.start, ids.pad, ids.end) == (known, known + 1, known + 2)
    embed, head = model.get_input_embeddings().weight, model.get_output_embeddings().weight
    assert embed.shape[0] == rows  # no resize: the ids fit in the spare rows
    assert torch.equal(embed[:known], before[:known])
    assert torch.equal(embed[ids.start], embed[model.config.vision_start_token_id])
    assert torch.equal(head[ids.start], head[model.config.vision_start_token_id])
    assert torch.allclose(embed[ids.pad], before[:known].mean(0), atol=1e-6)
    # present tokens are left alone (their rows are trained)
    trained = embed[ids.pad].clone() + 1.0
    with torch.no_grad():
        embed[ids.pad] = trained
    assert add_visual_thought_tokens(model, tokenizer) == ids and torch.equal(embed[ids.pad], trained)


def test_8b_config_on_meta_device_takes_the_vt_token_path():
    """The full-size config instantiates (meta device: no memory) and visual thoughts fit its unused rows."""
    from transformers import AutoConfig, DynamicCache, Qwen3VLForConditionalGeneration

    config = AutoConfig.from_pretrained(REPO / "configs" / "qwen3-vl-8b")
    assert config.text_config.hidden_size == 4096 and config.text_config.num_hidden_layers == 36
    assert config.vision_config.out_hidden_size == 4096 and config.text_config.vocab_size == 151936
    assert config.text_config.rope_parameters["mrope_section"] == [24, 20, 20]
    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration(config)
    assert 8.7e9 < sum(p.numel() for p in model.parameters()) < 8.8e9
    tokenizer = train_tokenizer(default_corpus(10), 400, visual_thought_tokens=None)
    ids = add_visual_thought_tokens(model, tokenizer)
    assert model.get_input_embeddings().weight.shape == (151936, 4096)  # not shrunk to len(tokenizer)
    with torch.inference_mode():
        cache = DynamicCache(config=config.text_config)
        language_model = model.model.language_model
        language_model(input_ids=torch.tensor([[1, 2, 3]], device="meta"), cache=cache, use_cache=True)
        span = torch.tensor([ids.span(16)], device="meta")
        positions = torch.arange(3, 21, device="meta").view(1, 1, -1).expand(3, 1, -1)
        out = language_model(input_ids=span, position_ids=positions, cache=cache, use_cache=True)
    assert out.last_hidden_state[0, 1:17].shape == (16, 4096)  # H: K x d


def test_a_hub_base_that_is_not_cached_is_a_clear_error_not_a_download(tiny_checkpoint, tmp_path):
    import shutil

    from planner.modeling import ModelLoadError

    root = tmp_path / "hub-base"
    shutil.copytree(tiny_checkpoint, root, ignore=shutil.ignore_patterns("base"))
    manifest = Manifest.load(root)
    manifest.base_model = "Qwen/Qwen3-VL-8B-Instruct"
    manifest.save(root)
    with pytest.raises(ModelLoadError, match="nothing is downloaded unless allow_download is set"):
        load_planner_model(root)


def test_projection_head_round_trip_and_bad_files(tmp_path):
    from planner.latent import (
        ProjectionHead,
        ProjectionHeadConfig,
        ProjectionHeadError,
        decode_latent,
        encode_latent,
        load_projection_head,
        save_projection_head,
    )

    head = ProjectionHead(ProjectionHeadConfig(in_features=64, out_features=32, hidden_features=48))
    path = save_projection_head(head, tmp_path / "f_phi.safetensors")
    loaded = load_projection_head(path)
    h = torch.randn(16, 64)
    assert loaded.config == head.config and torch.equal(loaded(h), head(h)) and loaded(h).shape == (16, 32)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ProjectionHeadError, match="not a readable safetensors"):
        load_projection_head(tmp_path / "junk.safetensors")
    with pytest.raises(ProjectionHeadError, match="not found"):
        load_projection_head(tmp_path / "missing.safetensors")
    latent = encode_latent(h, step=3)
    assert latent.shape == (16, 64) and latent.step == 3
    assert np.array_equal(decode_latent(latent), h.numpy())
