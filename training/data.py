"""Training examples from a generated dataset folder (``python -m sim_harness datagen``; ``docs/datasets.md``).

One line of ``examples.jsonl`` is one ``ExampleRecord``: the observation (``image``), the prompt's fields, the full
assistant output (``trace``) and one ``ExampleStep`` per reasoning step. The visual thoughts of the trace are, in
order, the steps whose modality is ``visual_thought``; each is aligned to that step's ``future_image``. A perception
folder (``datagen perception``) holds ``PerceptionRecord`` lines instead: an image, a question and its answer, for
pretraining a base; they have no prompt style and no thoughts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from pydantic import ValidationError

from planner.grammar import VT_START, visual_thought_span
from sim_harness.datagen.perception import PerceptionRecord
from sim_harness.datagen.records import ExampleRecord

EXAMPLES = "examples.jsonl"
FINISHED_MARKER = "stats.json"  # datagen writes it last


class DataError(ValueError):
    """A dataset that cannot be trained on as configured, with what is wrong and where."""


@dataclass(frozen=True)
class TrainingExample:
    record: ExampleRecord | PerceptionRecord
    root: Path  # the dataset folder; the record's image paths are relative to it

    @property
    def is_perception(self) -> bool:
        return isinstance(self.record, PerceptionRecord)

    @property
    def image_path(self) -> Path:
        return self.root / self.record.image

    @property
    def thought_images(self) -> list[Path]:
        """The future image of each visual thought, in trace order."""
        if self.is_perception:
            return []
        return [self.root / s.future_image for s in self.record.steps if s.modality == "visual_thought"]


def load_examples(folders: Sequence[str | Path], *, prompt_style: str, k: int) -> list[TrainingExample]:
    """Every example of the finished dataset folders, in order, checked against the run's prompt style and K."""
    if isinstance(folders, (str, Path)):
        folders = [folders]
    return [e for folder in folders for e in _load_folder(Path(folder), prompt_style, k)]


@dataclass(frozen=True)
class Restatement:
    """What the folders' traces restate after each step (``datagen variant --restate-points [--restate-occupants]``):
    the checkpoint trained on them says so in planner.json, and the runtime writes that part of the trace."""

    points: bool = False  # the target's listed point
    occupants: bool = False  # and what is in or on the target, with their points


_RESTATE_OPTIONS = {"points": "--restate-points", "occupants": "--restate-occupants"}


def restatement_of(folders: Sequence[str | Path]) -> Restatement:
    """The folders' restatement, as their stats.json records it. Folders that disagree are an error: the model
    could not tell which traces the runtime should complete."""
    said: dict[str, Restatement] = {}
    for folder in folders:
        stats = json.loads((Path(folder) / FINISHED_MARKER).read_text())
        modality = stats.get("modality") if isinstance(stats.get("modality"), dict) else {}
        said[str(folder)] = Restatement(points=bool(modality.get("restate_points")),
                                        occupants=bool(modality.get("restate_occupants")))
    for part, option in _RESTATE_OPTIONS.items():
        values = {f: getattr(r, part) for f, r in said.items()}
        if len(set(values.values())) > 1:
            restated = ", ".join(f for f, v in values.items() if v)
            plain = ", ".join(f for f, v in values.items() if not v)
            raise DataError(f"a stage mixes traces made with {option} ({restated}) and without it ({plain}); "
                            f"generate every folder of the stage with or without {option}")
    return next(iter(said.values()), Restatement())


def _load_folder(root: Path, prompt_style: str, k: int) -> list[TrainingExample]:
    path = root / EXAMPLES
    if not path.is_file():
        raise DataError(f"{root}: no {EXAMPLES}; generate it with `python -m sim_harness datagen ... --out {root}`")
    if not (root / FINISHED_MARKER).is_file():
        raise DataError(f"{root}: no {FINISHED_MARKER}, so the dataset is not finished; run its generation again")
    examples = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            kind = PerceptionRecord if '"kind":"perception"' in line.replace(" ", "") else ExampleRecord
            record = kind.model_validate_json(line)
        except ValidationError as exc:
            raise DataError(f"{path}:{number}: not an example record ({exc.error_count()} errors: {exc.errors()[0]['msg']})") from exc
        example = TrainingExample(record, root)
        _check(example, f"{path}:{number} ({record.id})", prompt_style, k)
        examples.append(example)
    if not examples:
        raise DataError(f"{path}: no examples")
    return examples


def _check(example: TrainingExample, where: str, prompt_style: str, k: int) -> None:
    record = example.record
    if example.is_perception:  # any style may pretrain on scene descriptions
        if not example.image_path.is_file():
            raise DataError(f"{where}: image {example.image_path} not found")
        return
    if record.style != prompt_style:
        raise DataError(f"{where}: written for the {record.style!r} prompt style, but the run trains {prompt_style!r}")
    n_thoughts = record.trace.count(VT_START)
    if n_thoughts and record.k != k:
        raise DataError(f"{where}: visual thoughts have k={record.k} pads, but the run's num_latent_tokens is {k}")
    if record.trace.count(visual_thought_span(k)) != n_thoughts:
        raise DataError(f"{where}: a visual thought in the trace is not <|vt_start|> + {k} pads + <|vt_end|>")
    if n_thoughts != len(example.thought_images):
        raise DataError(
            f"{where}: the trace has {n_thoughts} visual thoughts but {len(example.thought_images)} steps are "
            "labelled visual_thought"
        )
    for image in [example.image_path, *example.thought_images]:
        if not image.is_file():
            raise DataError(f"{where}: image {image} not found")
