"""A dataset folder and its modality variants.

Layout (``docs/datasets.md``)::

    datagen.json           generation settings (suite, seed, image size, mid-episode, n)
    demonstrations.jsonl   one replayed, annotated demonstration per instance index (the simulated part)
    images/                448² PNG observations: images/i<index>/t<t>.png is the scene after t actions
    examples.jsonl         one modality variant: one training example per line
    stats.json             that variant's statistics; written last, so a folder without it is not finished

A variant (``write_variant``) is derived from ``demonstrations.jsonl`` alone: any strategy, share, threshold or
expander can be written again, into the same folder or another one that links the source's images.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Optional, Sequence

from pydantic import TypeAdapter, ValidationError

from apivot_client.task_language import parse_goal
from sim_harness.evaluation.runner import git_state

from .examples import ExampleSlice, build_example, restate_target_points, slices, step_views
from .expand import Expander, TemplateExpander
from .llm_expand import LLMExpander, LLMExpanderConfig
from .modality import ModalityPolicy, assign, eligible, threshold_for_share
from .records import DemonstrationLine, DemonstrationRecord, SkippedRecord
from .stats import TokenCounter, dataset_stats

DATAGEN_JSON = "datagen.json"
DEMONSTRATIONS = "demonstrations.jsonl"
IMAGES = "images"
EXAMPLES = "examples.jsonl"
STATS = "stats.json"
LLM_CACHE = "llm_expansions.jsonl"
SETTINGS_KEYS = ("suite", "seed", "image_size", "mid_episode", "n")

LINE = TypeAdapter(DemonstrationLine)


class DatasetError(Exception):
    """A dataset folder that cannot be used as asked; the message says what is wrong and what to do."""


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write through a temporary name, fsync and rename, so a reader never finds half a file under the real name."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_settings(folder: Path) -> dict[str, Any]:
    path = folder / DATAGEN_JSON
    if not path.is_file():
        raise DatasetError(f"{folder}: no {DATAGEN_JSON}; this is not a generated dataset folder")
    try:
        settings = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not JSON ({exc.msg})") from exc
    missing = [k for k in SETTINGS_KEYS if not isinstance(settings, dict) or k not in settings]
    if missing:
        raise DatasetError(f"{path}: missing {', '.join(missing)}")
    return settings


class DemonstrationLog:
    """``demonstrations.jsonl``, appended one whole line per instance with an fsync, from one process.

    Opening it repairs an interrupted run: a torn last line (the only damage an interruption can cause) is cut off,
    so appending continues cleanly after the last finished demonstration."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / DEMONSTRATIONS
        self.lines: list[DemonstrationLine] = []
        if self.path.exists():
            raw = self.path.read_bytes()
            keep = 0
            for number, line in enumerate(raw.splitlines(keepends=True), start=1):
                try:
                    if not line.endswith(b"\n"):
                        raise ValueError("torn")
                    self.lines.append(LINE.validate_json(line))
                except (ValueError, ValidationError) as exc:
                    if keep + len(line) < len(raw):
                        raise DatasetError(f"{self.path}: line {number} is damaged ({exc}); regenerate the dataset") from exc
                    break  # the line an interruption cut short
                keep += len(line)
            if keep < len(raw):
                with open(self.path, "r+b") as f:
                    f.truncate(keep)

    def append(self, line: DemonstrationLine) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line.model_dump_json() + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.lines.append(line)

    @property
    def next_index(self) -> int:
        return self.lines[-1].index + 1 if self.lines else 0

    def demonstrations(self) -> list[DemonstrationRecord]:
        return [line for line in self.lines if isinstance(line, DemonstrationRecord)]

    def n_examples(self) -> int:
        return sum(len(d.starts) for d in self.demonstrations())


def read_demonstrations(folder: Path) -> list[DemonstrationLine]:
    path = folder / DEMONSTRATIONS
    if not path.is_file():
        raise DatasetError(f"{folder}: no {DEMONSTRATIONS}; generate the dataset first")
    lines = []
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        try:
            lines.append(LINE.validate_json(raw))
        except ValidationError as exc:
            raise DatasetError(f"{path}: line {number} is not a demonstration record ({exc.error_count()} errors)") from exc
    return lines


@dataclass(frozen=True)
class VariantConfig:
    """How one modality variant of a dataset is written."""

    modality: ModalityPolicy = field(default_factory=ModalityPolicy)
    k: int = 16  # pad tokens per visual thought: the checkpoint's num_latent_tokens
    expander: Literal["deterministic", "llm"] = "deterministic"
    llm: Optional[LLMExpanderConfig] = None
    tokenizer: Optional[Path] = None  # default: checkpoints/tiny-random when present, else whitespace tokens
    restate_points: bool = False  # each step's text ends with its target's listed point (examples.restate_target_points)
    restate_occupants: bool = False  # ... and goes on with what is already in or on that target, with their points

    def __post_init__(self) -> None:
        if not 1 <= self.k <= 256:
            raise ValueError(f"k must be in [1, 256], got {self.k}")
        if self.expander == "llm" and self.llm is None:
            raise ValueError("the llm expander needs a base URL and a model")
        if self.restate_occupants and not self.restate_points:
            raise ValueError("--restate-occupants goes on from a restated point: pass --restate-points too")


def pieces_of(demos: Iterable[DemonstrationRecord], n: int) -> list[ExampleSlice]:
    """The dataset's first n examples, in instance order then start order."""
    out: list[ExampleSlice] = []
    for demo in demos:
        for piece in slices(demo, demo.starts):
            if len(out) == n:
                return out
            out.append(piece)
    return out


def _expander(config: VariantConfig, seed: int, out: Path) -> Expander:
    fallback = TemplateExpander(seed)
    if config.expander == "deterministic":
        return fallback
    assert config.llm is not None
    return LLMExpander(config.llm, fallback, cache_path=out / LLM_CACHE)


def _link(out: Path, src: Path, name: str) -> None:
    """Make out/name refer to src/name (a relative symlink), so variants share the source's files."""
    target = out / name
    if target.is_symlink():
        target.unlink()
    elif target.exists():
        raise DatasetError(f"{target} exists and is not a link; write the variant into a new folder")
    target.symlink_to(os.path.relpath((src / name).resolve(), out.resolve()))


def choose_modalities(pieces: Sequence[ExampleSlice], policy: ModalityPolicy) -> tuple[Optional[float], list[list[bool]]]:
    """The adaptive threshold in force (searched over the whole set unless given) and each example's labels."""
    threshold = policy.threshold
    if policy.strategy == "adaptive" and threshold is None:
        steps = [s for piece in pieces for s in piece.subgoals]
        threshold = threshold_for_share([s.tightness for s in steps if eligible(s.constraint_type)], len(steps), policy.share)
    labels = [
        assign(policy, p.id, [s.constraint_type for s in p.subgoals], [s.tightness for s in p.subgoals], threshold)
        for p in pieces
    ]
    return threshold, labels


def make_folder(path: Path) -> None:
    if path.exists() and not path.is_dir():
        raise DatasetError(f"{path} exists and is not a folder")
    path.mkdir(parents=True, exist_ok=True)


def _prepare(src: Path, out: Path, settings: dict[str, Any], n: int) -> None:
    """Make ``out`` ready for a variant: linked to ``src`` when it is another folder, and without the old variant
    (removed before the new one is half-written)."""
    make_folder(out)
    if src.resolve() != out.resolve():
        for name in (DEMONSTRATIONS, IMAGES):
            _link(out, src, name)
        write_atomic(out / DATAGEN_JSON, json.dumps({**settings, "n": n, "source": str(src)}, indent=2) + "\n")
    for name in (STATS, EXAMPLES):
        (out / name).unlink(missing_ok=True)


def write_variant(src: Path, out: Path, config: VariantConfig, *, n: Optional[int] = None) -> dict[str, Any]:
    """Write ``examples.jsonl`` and ``stats.json`` of one modality variant of the dataset in ``src`` into ``out``."""
    src, out = Path(src), Path(out)
    settings = read_settings(src)
    n = settings["n"] if n is None else n
    if n < 1:
        raise DatasetError(f"a variant needs at least one example, got n={n}")
    lines = read_demonstrations(src)
    pieces = pieces_of((line for line in lines if isinstance(line, DemonstrationRecord)), n)
    if len(pieces) < n:
        raise DatasetError(
            f"{src} holds {len(pieces)} examples, fewer than the {n} asked for; run the generation again to finish it"
        )
    _prepare(src, out, settings, n)

    policy = config.modality
    threshold, labels = choose_modalities(pieces, policy)
    style = "text" if policy.strategy == "text" else "apivot"
    expander = _expander(config, settings["seed"], out)
    texts = expander.expand_all(
        [(p.id, parse_goal(p.demo.goal), step_views(p, vt), style) for p, vt in zip(pieces, labels)]
    )
    if config.restate_points:
        texts = [restate_target_points(p, tx, occupants=config.restate_occupants) for p, tx in zip(pieces, texts)]
    examples = [build_example(p, vt, tx, style=style, k=config.k) for p, vt, tx in zip(pieces, labels, texts)]
    write_atomic(out / EXAMPLES, "".join(ex.model_dump_json() + "\n" for ex in examples))

    modality: dict[str, Any] = {"strategy": policy.strategy, "restate_points": config.restate_points,
                                "restate_occupants": config.restate_occupants}
    if policy.strategy == "adaptive":
        modality.update(target_share=None if policy.threshold is not None else policy.share, threshold=threshold)
    if policy.strategy == "random":
        modality.update(p=policy.p, seed=policy.seed)
    stats = dataset_stats(
        examples,
        tokens=TokenCounter(config.tokenizer),
        modality=modality,
        expander=expander.report(),
        generation=_generation_stats(settings, lines, pieces),
    )
    stats["code"] = {"created_with": settings.get("created_with"), "written_with": git_state()}
    write_atomic(out / STATS, json.dumps(stats, indent=2) + "\n")
    return stats


def _generation_stats(settings: dict[str, Any], lines: Sequence[DemonstrationLine], pieces: Sequence[ExampleSlice]):
    """Settings, and what the simulation left out of the instances the set uses."""
    last = max(p.demo.index for p in pieces)
    skipped = [line for line in lines if isinstance(line, SkippedRecord) and line.index < last]
    used = {p.demo.index: p.demo for p in pieces}
    return {
        **{k: settings[k] for k in ("suite", "seed", "image_size", "mid_episode")},
        "skipped_instances": len(skipped),
        "skip_reasons": dict(sorted(Counter(s.reason.split(":")[0] for s in skipped).items())),
        "excluded_starts": sum(d.excluded_starts for d in used.values()),
    }
