"""The per-request policy of a decode: sampling, the modes, the budgets and the grammar's step tracking.

A visual thought is ``<|vt_start|> <|vt_pad|> x K <|vt_end|>``. Its pads have fixed input embeddings, so once the
model samples ``<|vt_start|>`` the whole span is known and is fed as ONE chunk in one forward. The last-layer
(post-norm) hidden states at the K pads are the latent visual state H (K x d); their keys and values stay in the
KV cache, so every later token attends to them. The logits at ``<|vt_end|>`` give the next text token.

Latent feedback (the checkpoint's ``latent_feedback``): with ``none`` the pads enter as the ``<|vt_pad|>``
embedding and H is only read out. With ``projected``, once a thought's chunk has given H, the span is fed again with
Z = f_phi(H) [K, d] as the pads' input embeddings — the input path Stage 1 trains with Z_gt — so every later token
attends to keys and values computed from the imagined future state: two chunk forwards per thought, never K steps.
The second forward's logits at ``<|vt_end|>`` give the next token; H stays the first forward's.

Modes (per request): ``adaptive`` — the model decides; ``always`` — each ``Step k:`` carries exactly one visual
thought (the runtime inserts it before the step ends if the model did not, rewinding the cache over the next
step's marker when needed; a second one is masked); ``oracle`` — as ``always``, and the i-th thought's pads take
the i-th ground-truth latent Z_gt (the planner's own encoding of a future image) as input instead of being
generated, for either feedback variant; thoughts past the last oracle latent are generated; ``never`` —
``<|vt_start|>`` is masked. The ``text`` prompt style masks the visual-thought and think tokens.
``max_reasoning_tokens`` bounds the reasoning section: when it is spent the runtime closes it
(``</think><answer>\\n``, or ``\\nAnswer:\\n`` for the text style) and the model writes the answer.
``max_new_tokens`` bounds everything (finish_reason ``length``).

The policy feeds through a sequence (``planner.sequence.CachedSequence`` alone, ``planner.batching.BatchedSequence``
in a batch) and never sees which: the model step is the sequence's business.
"""

from __future__ import annotations

import bisect
import secrets
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Mapping, Optional, Sequence

import torch
from tokenizers.decoders import DecodeStream

from .grammar import ANSWER_CLOSE, STEP_MARK, settled_length, split_output
from .prompts import RESTATEMENT_OPENED
from .sequence import CachedSequence, checked_between_layers

if TYPE_CHECKING:
    from .batching import BatchEngine
    from .decoding import Decoder

Mode = str  # "adaptive" | "always" | "oracle" | "never"
ONE_PER_STEP_MODES = ("always", "oracle")  # every step carries exactly one visual thought


@dataclass(frozen=True)
class DecodeSettings:
    mode: Mode = "adaptive"
    max_new_tokens: int = 1024
    max_reasoning_tokens: Optional[int] = None
    temperature: float = 0.0  # 0: greedy
    top_p: float = 1.0
    seed: Optional[int] = None
    # Decode exactly max_new_tokens: end-of-sequence ids are masked (as generate(min_new_tokens=...) does) and the
    # end of the answer does not stop. For benchmarks of an untrained model; requests always stop.
    ignore_stops: bool = False
    # name -> the token ids of ``u, v]``, its point as the prompt lists it; set for a checkpoint whose traces restate
    # their targets' points (planner.json ``restated_points``): after ``Target NAME: [`` the runtime writes them.
    restated_point_ids: Optional[Mapping[str, tuple[int, ...]]] = None


@dataclass
class VisualThought:
    token_index: int  # index of its <|vt_start|> among the generated tokens
    step: Optional[int]  # the ``Step k`` it belongs to (None before the first step marker)
    forced: bool  # inserted by the runtime (modes "always" and "oracle"), not sampled
    latent_state: torch.Tensor  # H: [K, d], float32, on the cpu
    oracle: bool = False  # its pads took a ground-truth latent Z_gt instead of the model's own state


@dataclass
class DecodeOutput:
    text: str
    token_ids: list[int]
    finish_reason: str  # "stop" | "length"
    visual_thoughts: list[VisualThought]
    prompt_tokens: int
    image_tokens: int
    reasoning_tokens: int  # generated up to and including the close of the reasoning section
    answer_tokens: int
    seed: Optional[int]
    prefill_ms: float
    decode_ms: float
    forward_ms: list[float] = field(default_factory=list)  # per forward after prefill (benchmarks read it)


def sampling_probabilities(logits: torch.Tensor, temperature: float, top_p: float) -> torch.Tensor:
    """The distribution to sample from: softmax(logits / temperature) cut to the top_p nucleus. [V] float64.

    Safe for every temperature > 0 and top_p > 0 a request may send (1e-300 included): in float64 the scalars stay
    non-zero, the largest logit is subtracted first (it becomes 0 and every other one <= 0, so a tiny temperature
    sends them to -inf, never to NaN) and the nucleus always keeps the most likely token. Such values sample the
    argmax, i.e. they decode greedily.
    """
    scaled = (logits.double() - logits.max()) / temperature
    probs = torch.softmax(scaled, dim=-1)
    if top_p < 1.0:
        sorted_probs, order = torch.sort(probs, descending=True)
        keep = torch.cumsum(sorted_probs, dim=-1) - sorted_probs < top_p  # the nucleus
        keep[0] = True
        probs = torch.zeros_like(probs).scatter_(0, order[keep], sorted_probs[keep])
    return probs


class DecodeRun:
    """One request's decoding: sampling, the mode policy, the reasoning budget and the step tracking."""

    def __init__(self, decoder: Decoder, batch, settings: DecodeSettings, check: Callable[[], None],
                 oracle_latents: Optional[torch.Tensor] = None, engine: Optional["BatchEngine"] = None,
                 on_event: Optional[Callable[[str, dict], None]] = None):
        self.d = decoder
        self.on_event = on_event
        self.emitted = 0  # chars of the trace the listener holds
        self.agreed = 0  # how many of them still read as this trace does (a truncation lowers it)
        self.settings = settings
        self.check = check  # raises once the request's deadline passed or it was cancelled
        self.mode = settings.mode if decoder.style == "apivot" else "never"
        self.one_per_step = self.mode in ONE_PER_STEP_MODES
        self.oracle_latents = list(oracle_latents) if self.mode == "oracle" and oracle_latents is not None else []
        self.span_len = decoder.k + 2
        self.forced_span_len = len(decoder.space_ids) + self.span_len  # an inserted thought with its space
        self.prompt_tokens = int(batch["input_ids"].shape[1])
        image_id = decoder.model.config.image_token_id
        self.image_tokens = int((batch["input_ids"] == image_id).sum())
        self.seed = settings.seed
        self.generator = None
        if settings.temperature > 0:
            if self.seed is None:
                self.seed = secrets.randbits(63)
            self.generator = torch.Generator(device=decoder.bundle.device).manual_seed(self.seed)

        self.tokens: list[int] = []
        self.pieces: list[str] = []  # decoded text of each token ('' while a UTF-8 character is incomplete)
        self.ends: list[int] = []  # char offset where each token's text ends
        self.text = ""
        self.stream = DecodeStream(skip_special_tokens=False)
        self.answer_start: Optional[int] = None  # token index where the answer section begins
        self.visual_thoughts: list[VisualThought] = []
        self.step = 0  # number of step markers seen
        self.step_has_vt = False
        self.scan_from = 0  # char offset after the last step marker
        self.finish: Optional[str] = None
        self.forward_ms: list[float] = []

        started = time.perf_counter()
        capacity = settings.max_new_tokens + self.forced_span_len + 8
        check()
        with checked_between_layers(decoder.model, check):
            # In a batch the prefill's cache is copied into the batch's, so it needs no room past the prompt.
            prefilled = CachedSequence(decoder, batch, capacity, allotment=0 if engine else 256)
        self.seq = engine.open(prefilled) if engine is not None else prefilled
        self.prefill_ms = (time.perf_counter() - started) * 1e3

    # ---- state ---------------------------------------------------------------------------------------------------
    @property
    def in_reasoning(self) -> bool:
        return self.answer_start is None

    @property
    def reasoning_count(self) -> int:
        return len(self.tokens) if self.answer_start is None else self.answer_start

    def _room(self) -> float:
        """Reasoning tokens still free before the budget must be spent on closing the section."""
        budget = self.settings.max_reasoning_tokens
        if budget is None:
            return float("inf")
        return budget - self.reasoning_count - len(self.d.close_reasoning_ids)

    def _fits(self, n: int) -> bool:
        return len(self.tokens) + n <= self.settings.max_new_tokens

    def _step_needs_vt(self) -> bool:
        return self.one_per_step and self.step > 0 and not self.step_has_vt

    def _vt_allowed(self) -> bool:
        if self.mode == "never" or not self.in_reasoning:
            return False
        if self.one_per_step and not self._step_needs_vt():
            return False
        return self._room() >= self.span_len and self._fits(self.span_len)

    # ---- feeding -------------------------------------------------------------------------------------------------
    def _feed(self, ids: list[int], *, pad_inputs: Optional[torch.Tensor] = None) -> torch.Tensor:
        started = time.perf_counter()
        hidden = self.seq.feed(ids, pad_inputs=pad_inputs)
        self.forward_ms.append((time.perf_counter() - started) * 1e3)
        backend = self.d.tokenizer.backend_tokenizer
        for token in ids:
            piece = self.stream.step(backend, token) or ""
            self.tokens.append(token)
            self.pieces.append(piece)
            self.text += piece
            self.ends.append(len(self.text))
        return hidden

    def _emit_text(self) -> None:
        """Give the listener the trace's new text as ``("trace", {"offset", "text"})``: from ``offset`` on the trace
        now reads ``text``. An offset before the end of what was given means the runtime took text back (mode
        ``always`` rewinding over a step marker to insert the step's visual thought). Called once a token has been
        handled (never between a marker's last token and its rewind), so what is taken back is only ever a step
        marker still being written: the text before ``settled`` is final."""
        if self.on_event is not None and (self.agreed < len(self.text) or self.emitted != len(self.text)):
            # A truncation that nothing follows (a step marker taken back as the budget runs out) is sent too, as
            # empty text at the cut, or the listener's trace would keep the marker the plan does not have.
            self.on_event("trace", {"offset": self.agreed, "text": self.text[self.agreed :],
                                    "settled": self._settled()})
            self.emitted = self.agreed = len(self.text)

    def _settled(self) -> int:
        """Chars of the trace no rewind can reach: a rewind drops whole tokens from the one holding a step
        marker's first char, so the end of the last token before a marker the trace may be writing."""
        kept = bisect.bisect_right(self.ends, settled_length(self.text))  # tokens that end before it
        return self.ends[kept - 1] if kept else 0

    def _truncate(self, n_tokens: int) -> None:
        """Drop generated tokens from index n_tokens on, in the cache and in the text."""
        self.seq.rewind(len(self.tokens) - n_tokens)
        del self.tokens[n_tokens:], self.pieces[n_tokens:], self.ends[n_tokens:]
        self.text = self.text[: self.ends[-1] if self.ends else 0]
        self.stream = DecodeStream(skip_special_tokens=False)
        self.agreed = min(self.agreed, len(self.text))  # the next text given starts where the trace now ends

    def _visual_thought(self, *, forced: bool, prefix: Sequence[int] = ()) -> None:
        prefix = list(prefix)
        if not self._fits(len(prefix) + self.span_len):
            self.finish = "length"
            return
        start = len(self.tokens) + len(prefix)
        span = self.d.vt.span(self.d.k)
        oracle = self.oracle_latents.pop(0) if self.oracle_latents else None  # Z_gt [K, d] of this thought
        hidden = self._feed(prefix + span, pad_inputs=oracle)  # [len(prefix) + K + 2, d]
        offset = len(prefix) + 1
        latent = hidden[offset : offset + self.d.k]  # H: [K, d]
        if self.d.latent_feedback == "projected" and oracle is None:
            # The span again, its pads now carrying Z = f_phi(H): later tokens read the imagined state.
            started = time.perf_counter()
            self.seq.rewind(len(span))
            self.seq.feed(span, pad_inputs=self.d.project(latent))
            self.forward_ms.append((time.perf_counter() - started) * 1e3)
        self.visual_thoughts.append(VisualThought(start, self.step or None, forced, latent.float().cpu(),
                                                  oracle=oracle is not None))
        self.step_has_vt = True
        if self.on_event is not None:
            self._emit_text()  # the thought's text first, so that its offset is in the trace the listener has
            self.on_event("visual_thought", {"index": len(self.visual_thoughts) - 1, "step": self.step or None,
                                             "forced": forced, "oracle": oracle is not None,
                                             "offset": self.ends[start - 1] if start else 0})

    def _give_step_its_visual_thought(self) -> bool:
        """Insert the open step's visual thought (after a space, as reference traces write it, when that fits
        the budget); False when the reasoning budget cannot hold one."""
        room = self._room()
        if room < self.span_len:
            return False
        needs_space = self.text and not self.text[-1].isspace()
        prefix = self.d.space_ids if needs_space and room >= len(self.d.space_ids) + self.span_len else []
        self._visual_thought(forced=True, prefix=prefix)
        return True

    def _close_reasoning(self) -> None:
        ids = self.d.close_reasoning_ids + self.d.open_answer_ids
        if not self._fits(len(ids)):
            self.finish = "length"
            return
        boundary = len(self.tokens) + len(self.d.close_reasoning_ids)
        self._feed(ids)
        self.answer_start = boundary

    # ---- sampling ------------------------------------------------------------------------------------------------
    def _sample(self) -> int:
        blocked = set(self.d.always_blocked)
        if not self._vt_allowed():
            blocked.add(self.d.vt.start)
        if self.settings.ignore_stops:
            blocked |= self.d.bundle.stop_ids
        logits = self.seq.logits  # [V], fresh for this position
        logits.index_fill_(0, self.d.blocked_mask(frozenset(blocked)), float("-inf"))
        if self.settings.temperature <= 0:
            return int(torch.argmax(logits))
        probs = sampling_probabilities(logits, self.settings.temperature, self.settings.top_p)
        return int(torch.multinomial(probs, 1, generator=self.generator))

    # ---- the loop ------------------------------------------------------------------------------------------------
    def run(self) -> DecodeOutput:
        started = time.perf_counter()
        while self.finish is None:
            self.check()
            if not self._fits(1):
                self.finish = "length"
            elif self.in_reasoning and self._budget_spent():
                pass
            else:
                self._next_token()
            self._emit_text()
        return DecodeOutput(
            text=self.text,
            token_ids=list(self.tokens),
            finish_reason=self.finish,
            visual_thoughts=self.visual_thoughts,
            prompt_tokens=self.prompt_tokens,
            image_tokens=self.image_tokens,
            reasoning_tokens=self.reasoning_count,
            answer_tokens=len(self.tokens) - self.reasoning_count,
            seed=self.seed,
            prefill_ms=self.prefill_ms,
            decode_ms=(time.perf_counter() - started) * 1e3,
            forward_ms=self.forward_ms,
        )

    def _budget_spent(self) -> bool:
        """Spend what is left of the reasoning budget: the step's missing visual thought, then the close."""
        if self._step_needs_vt() and self._room() <= self.forced_span_len:
            if self._give_step_its_visual_thought():
                return True
        if self._room() < 1:
            self._close_reasoning()
            return True
        return False

    def _next_token(self) -> None:
        token = self._sample()
        if token in self.d.bundle.stop_ids:
            self.finish = "stop"
        elif token == self.d.vt.start:
            self._visual_thought(forced=False)
        elif token == self.d.bundle.think_close_id and self._step_needs_vt() and self._give_step_its_visual_thought():
            pass  # the last step was ending without its visual thought: it has one now, the model goes on
        else:
            self._feed([token])
            self._after_text_token(token)

    def _after_text_token(self, token: int) -> None:
        if not self.in_reasoning:
            answer_from = self.ends[self.answer_start - 1] if self.answer_start else 0
            if self.d.style == "apivot" and not self.settings.ignore_stops and ANSWER_CLOSE in self.text[answer_from:]:
                self.finish = "stop"
            return
        if self.d.style == "apivot" and token == self.d.bundle.think_close_id:
            self.answer_start = len(self.tokens)
            return
        if self.d.style == "text" and ":" in self.pieces[-1] and split_output(self.text, "text")[1] is not None:
            self.answer_start = len(self.tokens)
            return
        marker = STEP_MARK.search(self.text, self.scan_from)
        if marker is not None:
            self._on_step_marker(marker.start(), marker.end())
        elif self.settings.restated_point_ids:
            self._complete_restatement()

    def _complete_restatement(self) -> None:
        """A restatement just opened (``Target NAME: [``, NAME a listed object): write the point's digits as the
        object list has them, in one chunk. Why the runtime and not the model: the tiny planners learn to open a
        restatement at the right step, but never copy its digits from the prompt (docs/training.md); the answer
        reads its point from the restated one."""
        opened = RESTATEMENT_OPENED.search(self.text, max(0, len(self.text) - 160))
        ids = self.settings.restated_point_ids.get(opened.group(1)) if opened else None
        if ids and self._fits(len(ids)) and self._room() >= len(ids):
            self._feed(list(ids))

    def _on_step_marker(self, start: int, end: int) -> None:
        """A ``Step k:`` marker was just completed at chars [start, end)."""
        if self._step_needs_vt():
            # The previous step is ending without its visual thought: take the marker back, insert it, go on.
            self._rewind_to_char(start)
            if not self._give_step_its_visual_thought():
                self._close_reasoning()
            return
        if self.one_per_step and self._room() < self.forced_span_len:
            self._rewind_to_char(start)  # no budget left to give this step its visual thought: do not start it
            self._close_reasoning()
            return
        self.step += 1
        self.step_has_vt = False
        self.scan_from = end

    def _rewind_to_char(self, char: int) -> None:
        self._truncate(bisect.bisect_right(self.ends, char))
