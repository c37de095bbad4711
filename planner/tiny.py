"""Build tiny Qwen3-VL planner checkpoints offline: config -> random weights, a locally trained tokenizer, the
processor config and ``planner.json``.

Nothing is downloaded. The checkpoint has the layout of a real one (a ``base/`` folder laid out like a hub
Qwen3-VL folder, ``f_phi.safetensors``, ``planner.json``), so the runtime, the server and the training code load it
exactly as they would load ``Qwen/Qwen3-VL-8B-Instruct`` plus an adapter.

The tokenizer is byte-level BPE (Qwen2's pre-tokenizer split, single digits) trained on a corpus of the seed's
prompts and reference traces, with Qwen's special tokens and the visual-thought tokens appended after the BPE
vocabulary, as in Qwen's own tokenizer. ``train_tokenizer`` takes any list of texts, so a later issue can retrain it
on the harness's prompts and traces. The weights are random: such a checkpoint is UNTRAINED and its output is
arbitrary text.

CLI: ``python -m planner.tiny --out DIR [--config configs/tiny-qwen3vl.json] [--seed 0]``.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import torch
from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import GenerationConfig, PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from apivot_client.models import Action, SceneObject

from .grammar import ReferenceStep, render_trace
from .latent import ProjectionHead, ProjectionHeadConfig, save_projection_head
from .manifest import Manifest, VisualThoughtTokens, write_hashes
from .modeling import ImageTextProcessor, init_visual_thought_rows, visual_thought_token_ids
from .prompts import build_prompt
from apivot_client.task_language import Fact, Goal

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "tiny-qwen3vl.json"
UNTRAINED_NOTE = (
    "UNTRAINED: random weights from planner.tiny (a tiny Qwen3-VL config and a locally trained tokenizer). "
    "It exercises the whole pipeline; its output is arbitrary text, not a plan."
)

# Qwen2's pre-tokenizer split (words with a leading non-letter, single digits, punctuation runs, newlines, spaces)
# with one change: an object name (`bowl_2`, `<category>_<instance_id>`) is one piece, never joined to the character
# before it. Under Qwen's split the same object is ` bowl` `_` `2` in the object list and `(bowl` `_` `2` in an
# action, so naming the held object means matching two different tokens and then a lone digit several tokens on;
# here it is one token (BPE merges each frequent name whole) wherever it appears, which a 4-layer model can copy.
# Other words keep Qwen's split (atomic `(?>...)`, so a name's letters are never cut short to fit the word rule).
TINY_SPLIT_PATTERN = (
    r"\p{L}+(?:_\p{N}+)+|(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?(?>\p{L}+)(?!_\p{N})|\p{N}"
    r"| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)
# Qwen's control tokens the planner touches (special), then its think tags (added but not special, as in Qwen3).
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
QWEN_THINK_TOKENS = ("<think>", "</think>")

# ChatML as Qwen3-VL-Instruct renders it: no default system turn; an image item is
# <|vision_start|><|image_pad|><|vision_end|>; the generation prompt is "<|im_start|>assistant\n".
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message.role + '\\n' -}}"
    "{%- if message.content is string -%}{{- message.content -}}"
    "{%- else -%}{%- for item in message.content -%}"
    "{%- if item.type == 'image' or 'image' in item or 'image_url' in item -%}"
    "{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif 'text' in item -%}{{- item.text -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)


@dataclass
class TinySpec:
    """What ``configs/tiny-qwen3vl.json`` holds: the Qwen3-VL sub-configs and the checkpoint's settings.

    Token ids and ``text_config.vocab_size`` are not in it: they follow from the tokenizer.
    """

    text_config: dict
    vision_config: dict
    tokenizer_vocab_size: int = 2048  # BPE vocabulary, before the special tokens
    spare_embedding_rows: int = 32  # unused rows after the tokenizer's ids, as the 8B has (151669..151935)
    image_size: int = 256  # every square image is resized to image_size x image_size
    image_mean: Sequence[float] = (0.5, 0.5, 0.5)
    image_std: Sequence[float] = (0.5, 0.5, 0.5)
    num_latent_tokens: int = 16
    projection_hidden_features: Optional[int] = None
    prompt_style: str = "apivot"
    prompt_template: str = "seed"
    corpus_size: int = 160
    name: str = "tiny-random"
    notes: str = UNTRAINED_NOTE

    @classmethod
    def load(cls, path: str | Path = DEFAULT_CONFIG) -> "TinySpec":
        data = json.loads(Path(path).read_text())
        data.pop("$comment", None)
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(f"{path}: {exc}") from exc


# ----------------------------------------------------------------------------------------------------------------
# Tokenizer


def train_tokenizer(
    texts: Iterable[str],
    vocab_size: int,
    *,
    visual_thought_tokens: Optional[VisualThoughtTokens] = VisualThoughtTokens(),
) -> PreTrainedTokenizerFast:
    """Train a byte-level BPE tokenizer on ``texts`` and append Qwen's special tokens (and the vt tokens).

    ``vocab_size`` counts the BPE vocabulary (the 256 byte symbols included); the special tokens come after it.
    Pass ``visual_thought_tokens=None`` for a tokenizer that lacks them, as Qwen's own does.
    """
    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(TINY_SPLIT_PATTERN), behavior="isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=2,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(list(texts), trainer)
    bpe.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN_SPECIAL_TOKENS])
    bpe.add_tokens([AddedToken(t, special=False, normalized=False) for t in QWEN_THINK_TOKENS])
    if visual_thought_tokens is not None:
        vt = (visual_thought_tokens.start, visual_thought_tokens.pad, visual_thought_tokens.end)
        bpe.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in vt])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        clean_up_tokenization_spaces=False,
        model_max_length=32768,
    )
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


_CATEGORIES = {
    "food": ["zucchini", "tomato", "carrot", "potato", "eggplant", "onion", "pepper", "apple", "lemon", "cucumber"],
    "dish": ["bowl", "mug", "plate", "cup", "braiser", "pot", "pan", "basket"],
    "region": ["minifridge", "cabinet", "drawer", "shelf", "counter", "tray"],
}
_CONSTRAINTS = ["spatial capacity", "object accessibility", "ordering dependencies", "none"]
_INTENTS = [
    "I need to {verb} {obj} so that {goal_part}.",
    "Next, {obj} must be {verb_past} because it is a goal object.",
    "The next subgoal is to {verb} {obj}, which moves the task toward the goal.",
    "Before anything else I should {verb} {obj}.",
]
_JUSTIFICATIONS = [
    "Text reasoning is sufficient because this decision does not depend on where things are placed.",
    "I need a post-action image to verify that the remaining layout leaves enough free space.",
    "Visual verification is required since {region} is nearly full and the placement is tight.",
    "This is a symbolic precondition, so no visual check is needed.",
    "The placement must preserve room for the larger objects that come later.",
]


def _scene(rng: random.Random) -> tuple[Goal, list[SceneObject], list[str]]:
    region = f"{rng.choice(_CATEGORIES['region'])}_{rng.randint(1, 2)}"
    family = rng.choice(["containment", "sorting", "storing_leftovers"])
    if family == "containment":
        dish = rng.choice(_CATEGORIES["dish"])
        goal_objects = [f"{dish}_{i}" for i in range(1, rng.randint(2, 4) + 1)]
        goal = Goal("containment", tuple(goal_objects), region=region)
        others = []
    else:
        foods = rng.sample(_CATEGORIES["food"], 2)
        goal_objects = [f"{f}_{i}" for f in foods for i in range(1, rng.randint(1, 2) + 1)]
        containers = (f"braiser_{1}", f"braiser_{2}") if rng.random() < 0.5 else ("bowl_1", "bowl_2")
        goal = Goal(family, tuple(goal_objects), containers, region=region if family == "storing_leftovers" else None)
        others = list(containers)
    names = goal_objects + others + [region, f"counter_{rng.randint(1, 2)}"]
    names = list(dict.fromkeys(names))
    objects = [SceneObject(name=n, point=(rng.randint(0, 1000), rng.randint(0, 1000))) for n in names]
    facts = [Fact("door_closed" if rng.random() < 0.5 else "door_open", region).line()]
    facts += [Fact("on", n, names[-1]).line() for n in goal_objects[:2]]
    return goal, objects, facts


def _reference(rng: random.Random, goal: Goal, objects: list[SceneObject]) -> tuple[list[ReferenceStep], list[Action]]:
    target = goal.region or goal.containers[0]
    steps, plan = [], []
    if goal.region and rng.random() < 0.5:
        steps.append(ReferenceStep(f"I need to open {goal.region} first. The key constraint is none.", False))
        plan.append(Action(op="open", object=goal.region))
    for obj in goal.objects:
        container = goal.containers[rng.randint(0, 1)] if goal.containers else target
        intent = rng.choice(_INTENTS).format(
            verb=rng.choice(["pick", "place", "move"]), verb_past="placed", obj=obj, goal_part=goal.sentence()[:-1]
        )
        why = rng.choice(_JUSTIFICATIONS).format(region=container)
        text = f"{intent} The key constraint is {rng.choice(_CONSTRAINTS)}. {why}"
        steps.append(ReferenceStep(text, visual_thought=rng.random() < 0.5))
        u, v = rng.randint(0, 1000), rng.randint(0, 1000)
        plan += [Action(op="pick", object=obj), Action(op="place", object=obj, target=container, point=(u, v))]
    return steps, plan


def default_corpus(n: int = 160, *, seed: int = 0, k: int = 16) -> list[str]:
    """Prompts (both styles) and reference traces over varied kitchen scenes, for training a tokenizer."""
    rng = random.Random(seed)
    texts = []
    for i in range(n):
        goal, objects, facts = _scene(rng)
        style = "apivot" if i % 2 == 0 else "text"
        texts.append(
            build_prompt(style, goal=goal.sentence(), objects=objects, constraints=facts, n_arms=rng.randint(1, 2))
        )
        steps, plan = _reference(rng, goal, objects)
        texts.append(render_trace(steps, plan, style=style, k=k))
    return texts


# ----------------------------------------------------------------------------------------------------------------
# Processor, model, checkpoint


def build_processor(tokenizer: PreTrainedTokenizerFast, spec: TinySpec) -> ImageTextProcessor:
    """A Qwen3-VL processor that resizes every square image to spec.image_size (256: a 16 x 16 patch grid,
    merged to 8 x 8 image tokens, which pools exactly to 4 x 4 = 16 latent targets)."""
    vision = spec.vision_config
    pixels = spec.image_size * spec.image_size
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=vision["patch_size"],
        temporal_patch_size=vision["temporal_patch_size"],
        merge_size=vision["spatial_merge_size"],
        size={"shortest_edge": pixels, "longest_edge": pixels},
        image_mean=list(spec.image_mean),
        image_std=list(spec.image_std),
    )
    return ImageTextProcessor(image_processor=image_processor, tokenizer=tokenizer, chat_template=CHAT_TEMPLATE)


def build_model_config(spec: TinySpec, tokenizer: PreTrainedTokenizerFast) -> Qwen3VLConfig:
    """The Qwen3VLConfig for ``spec``, with token ids read from the tokenizer and spare embedding rows."""
    rows = len(tokenizer) + spec.spare_embedding_rows
    rows = -(-rows // 64) * 64
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    text = dict(spec.text_config, vocab_size=rows, pad_token_id=ids["<|endoftext|>"])
    return Qwen3VLConfig(
        text_config=text,
        vision_config=dict(spec.vision_config),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )


def build_tiny_checkpoint(
    out_dir: str | Path,
    spec: TinySpec | str | Path | None = None,
    *,
    seed: int = 0,
    corpus: Optional[Sequence[str]] = None,
    tokenizer_from: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a complete tiny checkpoint (``planner.json``, ``base/``, ``f_phi.safetensors``) to ``out_dir``.

    It is built in a temporary sibling folder and renamed into place, so a half-written checkpoint never exists
    under ``out_dir``. ``corpus`` defaults to ``default_corpus``; the weights come from ``torch.manual_seed(seed)``.
    ``tokenizer_from`` (a base folder) reuses that tokenizer instead of training one, so that a base with another
    architecture reads the same token ids as the one it is compared with.
    """
    out_dir = Path(out_dir)
    if not isinstance(spec, TinySpec):
        spec = TinySpec.load(spec or DEFAULT_CONFIG)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already exists (pass overwrite=True / --overwrite to replace it)")
    tmp = out_dir.with_name(f".{out_dir.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_checkpoint(tmp, spec, seed, corpus, tokenizer_from)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def _write_checkpoint(
    root: Path, spec: TinySpec, seed: int, corpus: Optional[Sequence[str]], tokenizer_from: str | Path | None
) -> None:
    if tokenizer_from is not None:
        tokenizer = PreTrainedTokenizerFast.from_pretrained(str(tokenizer_from))
    else:
        texts = list(corpus) if corpus is not None else default_corpus(spec.corpus_size, seed=seed, k=spec.num_latent_tokens)
        tokenizer = train_tokenizer(texts, spec.tokenizer_vocab_size)
    processor = build_processor(tokenizer, spec)
    config = build_model_config(spec, tokenizer)

    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(config).eval()
    vt_ids = visual_thought_token_ids(tokenizer)
    init_visual_thought_rows(model, vt_ids, known_rows=vt_ids.start)
    stop = [tokenizer.convert_tokens_to_ids("<|im_end|>"), tokenizer.convert_tokens_to_ids("<|endoftext|>")]
    model.generation_config = GenerationConfig(eos_token_id=stop, pad_token_id=stop[1], do_sample=False)
    hidden = config.text_config.hidden_size
    f_phi = ProjectionHead(
        ProjectionHeadConfig(hidden, config.vision_config.out_hidden_size, spec.projection_hidden_features)
    )

    base = root / "base"
    model.save_pretrained(base)
    # The hub's Qwen3-VL layout: preprocessor_config.json, tokenizer files, chat_template.jinja.
    processor.image_processor.save_pretrained(base)
    tokenizer.save_pretrained(base)
    (base / "chat_template.jinja").write_text(CHAT_TEMPLATE)
    save_projection_head(f_phi, root / "f_phi.safetensors")
    Manifest(
        name=spec.name,
        kind="model",
        base_model="base",
        projection_head="f_phi.safetensors",
        num_latent_tokens=spec.num_latent_tokens,
        prompt_style=spec.prompt_style,  # type: ignore[arg-type]
        prompt_template=spec.prompt_template,  # type: ignore[arg-type]
        notes=spec.notes,
    ).save(root)
    write_hashes(root)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The CLI; exits with 0 on success and 2 when the checkpoint cannot be written."""
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def build(
        out: Path = typer.Option(..., help="Folder to write the checkpoint to."),
        config: Path = typer.Option(DEFAULT_CONFIG, help="Tiny model config (JSON)."),
        seed: int = typer.Option(0, help="Seed of the random weights and of the tokenizer corpus."),
        tokenizer_from: Optional[Path] = typer.Option(
            None, help="A base folder whose tokenizer to reuse instead of training one (same token ids)."),
        overwrite: bool = typer.Option(False, help="Replace an existing folder."),
    ) -> None:
        """Build a tiny, UNTRAINED Qwen3-VL planner checkpoint offline."""
        try:
            path = build_tiny_checkpoint(out, config, seed=seed, tokenizer_from=tokenizer_from, overwrite=overwrite)
        except (FileExistsError, ValueError, OSError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
        typer.echo(f"wrote {path}")

    app(args=None if argv is None else list(argv), prog_name="python -m planner.tiny")


if __name__ == "__main__":
    main()
