"""From training examples to model batches, tokenized exactly as the runtime tokenizes and generates.

The user turn is what ``planner.decoding.Decoder.encode_prompt`` builds at inference: the observation image, then the
prompt of ``planner.prompts.build_prompt``, chat-templated with the generation prompt (``<|im_start|>assistant\\n``).
The assistant turn is the trace tokenized on its own and appended, as generated tokens are appended to the prompt
at inference, and it ends with the end-of-turn token the runtime stops at.

Labels: -100 on the prompt, on every ``<|vt_pad|>`` and ``<|vt_end|>`` (the runtime feeds them itself once it has
sampled ``<|vt_start|>``); ``<|vt_start|>`` keeps its label, so the model learns when to think. Every labelled
token is either a trace token (the reasoning section) or a plan token (the answer section and the end token).

Shapes: B = examples in the batch, L = longest sequence, P = image patches of the batch, K pads per thought,
N = visual thoughts in the batch, d_E = vision feature size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch
from PIL import Image

from planner.grammar import ANSWER_OPEN, THINK_CLOSE, split_output
from planner.modeling import ImageTextProcessor, VisualThoughtTokenIds
from planner.prompts import build_prompt

from .data import DataError, TrainingExample

IGNORE = -100
END_OF_TURN = "<|im_end|>"  # ChatML's end of the assistant turn; the runtime stops there


def load_image(path) -> Image.Image:
    """An observation as the server hands it to the planner: decoded, RGB."""
    with Image.open(path) as image:
        return image.convert("RGB")


def prompt_messages(image: Image.Image, prompt: str) -> list[dict]:
    """The user turn, as the runtime builds it: the image first, then the prompt."""
    return [{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": prompt}]}]


def answer_offset(trace: str, style: str) -> int:
    """Character offset where the answer section begins (``<answer>``, or the ``Answer:`` line); -1 if none."""
    if style == "apivot":
        close = trace.find(THINK_CLOSE)
        return -1 if close < 0 else trace.find(ANSWER_OPEN, close)
    reasoning, answer = split_output(trace, "text")
    return -1 if answer is None else len(reasoning)


@dataclass
class EncodedExample:
    input_ids: list[int]  # prompt + assistant turn
    labels: list[int]  # IGNORE where not supervised
    trace_mask: list[bool]  # labelled trace token
    plan_mask: list[bool]  # labelled plan token
    mm_token_type_ids: list[int]
    pixel_values: torch.Tensor  # [P_i, C*T*patch*patch]
    image_grid_thw: torch.Tensor  # [1, 3]
    thought_images: list  # future image paths, one per visual thought, in order
    prompt_length: int


class Collator:
    """Turns a list of ``TrainingExample`` into one right-padded batch (a dict of tensors)."""

    def __init__(
        self,
        processor: ImageTextProcessor,
        vt_ids: VisualThoughtTokenIds,
        *,
        k: int,
        prompt_style: str,
        prompt_template: str = "seed",
        visual_target: Optional[Callable[[object], torch.Tensor]] = None,  # path -> Z_gt [K, d_E]
    ):
        self.processor = processor
        self.tokenizer = processor.tokenizer
        self.vt = vt_ids
        self.k = k
        self.prompt_style = prompt_style
        self.prompt_template = prompt_template
        self.visual_target = visual_target
        self.end_id = self.tokenizer.convert_tokens_to_ids(END_OF_TURN)
        if self.end_id is None or self.tokenizer.convert_ids_to_tokens(self.end_id) != END_OF_TURN:
            raise DataError(f"the tokenizer has no {END_OF_TURN!r} token to end the assistant turn with")
        self.pad_id = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self.end_id

    @classmethod
    def of(cls, bundle) -> "Collator":
        """The collator of a loaded planner's bundle: its tokenizer, spans, prompt style and template, no targets."""
        return cls(bundle.processor, bundle.visual_thought_ids, k=bundle.num_latent_tokens,
                   prompt_style=bundle.prompt_style, prompt_template=bundle.prompt_template)

    # ---- one example ---------------------------------------------------------------------------------------------
    def prompt_batch(self, example: TrainingExample):
        """The processor's output for the user turn: exactly what the runtime prefills (a perception example's
        user turn is the image and its question)."""
        record = example.record
        if example.is_perception:
            return self.processor.apply_chat_template(
                prompt_messages(load_image(example.image_path), record.question), add_generation_prompt=True,
                tokenize=True, return_dict=True, return_tensors="pt",
            )
        prompt = build_prompt(
            self.prompt_style,  # type: ignore[arg-type]
            goal=record.goal,
            objects=record.objects,
            constraints=record.constraints,
            n_arms=record.n_arms,
            template=self.prompt_template,  # type: ignore[arg-type]
        )
        return self.processor.apply_chat_template(
            prompt_messages(load_image(example.image_path), prompt),
            add_generation_prompt=True,
            tokenize=True,
            return_dict=True,
            return_tensors="pt",
        )

    def encode(self, example: TrainingExample) -> EncodedExample:
        record = example.record
        prompt = self.prompt_batch(example)
        prompt_ids = prompt["input_ids"][0].tolist()
        if example.is_perception:  # the whole answer is supervised, as a plan is
            target, answer_at = record.answer, 0
        else:
            target, answer_at = record.trace, answer_offset(record.trace, self.prompt_style)
        if answer_at < 0:
            raise DataError(f"example {record.id}: the trace has no answer section for the {self.prompt_style} style")
        assistant = self.tokenizer(target + END_OF_TURN, add_special_tokens=False, return_offsets_mapping=True)
        ids = assistant["input_ids"]
        labels, trace_mask, plan_mask = [], [], []
        for token, (start, _) in zip(ids, assistant["offset_mapping"]):
            supervised = token not in (self.vt.pad, self.vt.end)
            labels.append(token if supervised else IGNORE)
            is_plan = start >= answer_at or token == self.end_id
            trace_mask.append(supervised and not is_plan)
            plan_mask.append(supervised and is_plan)
        self._check_spans(ids, record.id)
        n_prompt = len(prompt_ids)
        return EncodedExample(
            input_ids=prompt_ids + ids,
            labels=[IGNORE] * n_prompt + labels,
            trace_mask=[False] * n_prompt + trace_mask,
            plan_mask=[False] * n_prompt + plan_mask,
            mm_token_type_ids=prompt["mm_token_type_ids"][0].tolist() + [0] * len(ids),
            pixel_values=prompt["pixel_values"],
            image_grid_thw=prompt["image_grid_thw"],
            thought_images=example.thought_images,
            prompt_length=n_prompt,
        )

    def _check_spans(self, ids: list[int], example_id: str) -> None:
        """Every <|vt_start|> must be followed by exactly K pads and <|vt_end|>, as the runtime feeds them."""
        span = self.vt.span(self.k)
        starts = [i for i, t in enumerate(ids) if t == self.vt.start]
        if any(ids[i : i + len(span)] != span for i in starts) or ids.count(self.vt.pad) != self.k * len(starts):
            raise DataError(f"example {example_id}: a visual thought does not tokenize to start + {self.k} pads + end")

    # ---- a batch -------------------------------------------------------------------------------------------------
    def __call__(self, examples: Sequence[TrainingExample]) -> dict:
        return self.collate([self.encode(e) for e in examples])

    def collate(self, encoded: Sequence[EncodedExample]) -> dict:
        """The batch of examples already encoded (a caller that needs their positions encodes them once)."""
        length = max(len(e.input_ids) for e in encoded)

        def padded(rows, value, dtype):
            return torch.tensor([r + [value] * (length - len(r)) for r in rows], dtype=dtype)

        batch = {
            "input_ids": padded([e.input_ids for e in encoded], self.pad_id, torch.long),  # [B, L]
            "attention_mask": padded([[1] * len(e.input_ids) for e in encoded], 0, torch.long),  # [B, L]
            "mm_token_type_ids": padded([e.mm_token_type_ids for e in encoded], 0, torch.long),  # [B, L]
            "labels": padded([e.labels for e in encoded], IGNORE, torch.long),  # [B, L]
            "trace_mask": padded([e.trace_mask for e in encoded], False, torch.bool),  # [B, L]
            "plan_mask": padded([e.plan_mask for e in encoded], False, torch.bool),  # [B, L]
            "pixel_values": torch.cat([e.pixel_values for e in encoded]),  # [P, C*T*patch*patch]
            "image_grid_thw": torch.cat([e.image_grid_thw for e in encoded]),  # [B, 3]
        }
        # Z_gt in the order of the pads in input_ids, row-major over (batch, position): [N, K, d_E]
        thoughts = [path for e in encoded for path in e.thought_images]
        if self.visual_target is not None and thoughts:
            batch["visual_targets"] = torch.stack([self.visual_target(path) for path in thoughts])
        return batch


def model_inputs(batch: dict) -> dict:
    """The keys of a batch that ``Qwen3VLModel.forward`` takes."""
    keys = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw")
    return {k: batch[k] for k in keys}


def supervised_tokens(batch: dict) -> int:
    """Tokens that carry a loss (trace + plan), for throughput."""
    return int((batch["labels"] != IGNORE).sum())
