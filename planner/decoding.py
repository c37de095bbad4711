"""The decode loop's model side: prefill with the image, then one forward per token or per visual thought.

``Decoder`` holds what every request of a checkpoint shares: the model, the ids decoding never samples, the cached
step, its compiled twin, and ``decode``, which runs one request's policy (``planner.policy.DecodeRun``) through its
own KV cache (``planner.sequence.CachedSequence``) or through a batch's (``planner.batching``).

Forwards: the prefill (image, M-RoPE grid positions, DeepStack) runs the model's own forward. Every later feed — a
text token, a visual thought, the close of the reasoning section — runs ``Decoder.cached_step``: the same decoder
layers, final norm and lm_head with their weights, minus what a cached feed does not need — the causal-mask
construction (the mask is the filled cache slots, causal within the chunk), the rotary computation (the request's
cos/sin are computed once, by the model's rotary module) and the forward's argument and output handling. On a CPU
that overhead is most of a step: an eager PyTorch op costs a few microseconds whatever its size, and a step of the
tiny model is a few hundred of them.
``Decoder(compile_step=True)`` also compiles that step with ``torch.compile`` at warm-up for the two shapes decoding
repeats — one token and one visual thought (K + 2 tokens) — and keeps the eager one when compiling fails or the
compiled step disagrees with it. Without the second graph a compiled plan would pay ~5 compiled token steps per
visual thought; with it a visual thought costs about as much as one or two.

Shapes: n = tokens in one chunk, S = allocated cache slots, d = hidden size, h = head size, V = vocabulary rows.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from typing import TYPE_CHECKING, Callable, Optional

import torch
from PIL import Image

from .grammar import ANSWER_OPEN, THINK_CLOSE, THINK_OPEN, PromptStyle
from .interface import check_deadline
from .modeling import ModelLoadError, PlannerModel, single_token_id
from .policy import DecodeOutput, DecodeRun, DecodeSettings
from .sequence import CachedSequence

if TYPE_CHECKING:
    from .batching import BatchEngine

log = logging.getLogger(__name__)

# RoPE variants whose frequencies depend on the longest position of each call: a cached step and a full forward
# would rotate the same position differently, so the cache would not be the teacher-forced pass.
_LENGTH_DEPENDENT_ROPE = ("dynamic", "longrope")


class Decoder:
    """Decodes planner traces with a loaded ``PlannerModel``. Stateless between requests; safe to share.

    ``compile_step``: compile the cached step at ``warmup`` (~15 s on a 2-core CPU, a few seconds once inductor's
    on-disk cache holds the graph; on a CPU inductor needs a C++ compiler). Without it, or when compiling fails,
    the step runs eagerly.
    """

    def __init__(self, bundle: PlannerModel, *, compile_step: bool = False):
        self.bundle = bundle
        self.model = bundle.model
        self.language_model = bundle.model.model.language_model
        self.lm_head = bundle.model.lm_head
        self.tokenizer = bundle.tokenizer
        self.k = bundle.num_latent_tokens
        self.vt = bundle.visual_thought_ids
        self.latent_feedback = bundle.latent_feedback
        if self.latent_feedback == "projected" and bundle.f_phi is None:
            raise ModelLoadError("latent_feedback 'projected' needs the checkpoint's projection head f_phi")
        self.style: PromptStyle = bundle.prompt_style  # type: ignore[assignment]
        if self.style == "apivot" and bundle.think_close_id is None:
            raise ModelLoadError(f"the apivot prompt style needs {THINK_CLOSE!r} to be one token of the tokenizer")
        encode = lambda text: self.tokenizer(text, add_special_tokens=False)["input_ids"]  # noqa: E731
        self.space_ids = encode(" ")
        config = bundle.model.config
        # Never sampled: pads and ends are fed by the runtime, and a planner writes no image or video tokens.
        blocked = {self.vt.pad, self.vt.end, config.image_token_id, config.video_token_id,
                   config.vision_start_token_id, config.vision_end_token_id}
        if self.style == "apivot":
            self.close_reasoning_ids, self.open_answer_ids = [bundle.think_close_id], encode(ANSWER_OPEN + "\n")
        else:
            self.close_reasoning_ids, self.open_answer_ids = encode("\nAnswer:\n"), []
            think_ids = {single_token_id(self.tokenizer, THINK_OPEN), bundle.think_close_id} - {None}
            blocked |= think_ids | {self.vt.start}
        self.always_blocked = frozenset(blocked)
        self._mask_cache: dict[frozenset[int], torch.Tensor] = {}
        rope_type = (config.text_config.rope_parameters or {}).get("rope_type", "default")
        if any(kind in rope_type for kind in _LENGTH_DEPENDENT_ROPE):
            raise ModelLoadError(f"rope_type {rope_type!r} rescales its frequencies with the sequence length; the "
                                 "decode loop needs position embeddings that do not change as the sequence grows")
        self.compile_step = compile_step
        self.step = self.cached_step  # the compiled twin replaces it at warm-up when asked for and when it works

    # ------------------------------------------------------------------------------------------------------------
    def encode_prompt(self, image: Image.Image, prompt: str):
        """Chat-template the image + prompt as one user turn and run the processor; tensors on the model's device."""
        messages = [{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": prompt}]}]
        batch = self.bundle.processor.apply_chat_template(
            messages, add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt"
        )
        batch = batch.to(self.bundle.device)
        batch["pixel_values"] = batch["pixel_values"].to(self.bundle.dtype)
        return batch

    def blocked_mask(self, blocked: frozenset[int]) -> torch.Tensor:
        mask = self._mask_cache.get(blocked)
        if mask is None:
            mask = torch.tensor(sorted(blocked), dtype=torch.long, device=self.bundle.device)
            self._mask_cache[blocked] = mask
        return mask

    @torch.inference_mode()
    def warmup(self, batch) -> None:
        """Prefill, one visual-thought chunk and one token through the cache; then compile the step if asked to."""
        seq = CachedSequence(self, batch, capacity=self.k + 3)
        hidden = seq.feed(self.vt.span(self.k))
        if self.latent_feedback == "projected":
            seq.rewind(self.k + 2)
            seq.feed(self.vt.span(self.k), pad_inputs=self.project(hidden[1 : 1 + self.k]))
        seq.feed([int(torch.argmax(seq.logits))])
        if self.compile_step and not self.step_compiled:
            self._compile_step(batch)

    def project(self, latent_state: torch.Tensor) -> torch.Tensor:
        """Z = f_phi(H): [K, d] -> [K, d_E] (= d for Qwen3-VL), in the model's dtype, as pad input embeddings."""
        head = self.bundle.f_phi
        return head(latent_state.to(next(head.parameters()).dtype)).to(self.bundle.dtype)

    def cached_step(self, embeds, cos, sin, mask, cache):
        """n input embeddings through the decoder stack after the cached ones: the model's own layers, final norm
        and lm_head.

        embeds [1, n, d] (the tokens' embeddings, or Z at a thought's pads); cos, sin [1, n, h] (their rotary
        embeddings); mask [1, 1, n, S] (the cache slots each attends to: the filled ones before the chunk and the
        chunk causally); cache: the request's StaticCache, which each layer writes the chunk's keys and values into.
        Returns the last-layer (post-norm) hidden states [1, n, d] and the next-token logits [1, V].
        """
        text_model = self.language_model
        hidden = embeds  # [1, n, d]
        for layer in text_model.layers:
            hidden = layer(hidden, position_embeddings=(cos, sin), attention_mask=mask, cache=cache)
        hidden = text_model.norm(hidden)
        return hidden, self.lm_head(hidden[:, -1])

    def compiled_shape(self, n: int) -> bool:
        """Whether an n-token feed takes ``step`` (compiled when it compiled): one token or one visual thought."""
        return n == 1 or n == self.k + 2

    def _compile_step(self, batch) -> None:
        """Swap in ``torch.compile(cached_step)`` if it compiles here and agrees with the eager step.

        Two graphs serve every request: one token and one visual thought; the cache length is marked dynamic
        (requests differ in prompt and budget, caches grow), every other shape is fixed. On a CPU the C++ wrapper and
        skipping the guards on the modules (frozen for inference) take ~0.3 ms of Python off each step of the tiny
        model. The graphs read the weights at every call, so a second planner of the same architecture runs them with
        its own weights; one of another architecture gets them too (the module guards are skipped), fails the check
        below and decodes eagerly.

        On CUDA the step is also captured in CUDA graphs (inductor's cudagraph trees, what mode="reduce-overhead"
        turns on): at batch 1 an 8B step is ~36 x 15 small kernels whose launches cost about as much as reading the
        weights, and one graph replay launches them all. They apply here because StaticCache marks its key/value
        tensors as static addresses (mutated in place, never copied into the graph); a new cache (each request, each
        growth) is a new address, for which the tree records once more, without counting against its re-record
        limit. Hand-written ``torch.cuda.graphs`` would need one cache at fixed addresses shared by all requests.
        Outputs live in the graphs' memory pool and are overwritten by the next replay, so they are copied out
        (an [n, d] state and a [V] row).

        The check (``step_disagreement``) feeds one token and one visual thought whose pads carry a Z, three times (a
        CUDA graph is warmed up, then recorded, then replayed), through the eager and the compiled step from the same
        prompt.
        """
        on_cpu, on_cuda = self.bundle.device.type == "cpu", self.bundle.device.type == "cuda"
        options = {"guard_filter_fn": torch.compiler.skip_guard_on_all_nn_modules_unsafe, "cpp_wrapper": on_cpu,
                   "triton.cudagraphs": on_cuda}
        compiled = torch.compile(self.cached_step, fullgraph=True, dynamic=False, options=options)
        if on_cuda:
            graphed = compiled

            def compiled(*args):
                hidden, logits = graphed(*args)
                return hidden.clone(), logits.clone()

        span = self.vt.span(self.k)
        capacity = 3 * (1 + len(span)) + 1
        reference = CachedSequence(self, batch, capacity=capacity)
        token = [int(torch.argmax(reference.logits))]
        pad_inputs = torch.randn(self.k, self.model.config.text_config.hidden_size, generator=torch.Generator().manual_seed(0))
        pad_inputs = pad_inputs.to(self.bundle.device, self.bundle.dtype)  # a thought whose pads carry Z
        feeds = [(token, None), (span, pad_inputs)] * 3

        def run(seq):  # per feed: last-layer states [n, d] and next-token logits [V], copied
            return [(seq.feed(ids, pad_inputs=pads).clone(), seq.logits.clone()) for ids, pads in feeds]

        expected = run(reference)  # eager
        trial = CachedSequence(self, batch, capacity=capacity)
        started = time.perf_counter()
        try:
            self.step = compiled
            got = run(trial)
        except Exception as exc:  # no C++ compiler, an unsupported backend, an inductor bug: decode eagerly
            self.step = self.cached_step
            while exc.__cause__ is not None:  # dynamo wraps the backend's error, which names the problem
                exc = exc.__cause__
            first_line = (str(exc).strip().splitlines() or [""])[0]  # inductor appends pages of hints
            log.warning("torch.compile of the decode step failed, decoding eagerly: %s: %s", type(exc).__name__,
                        first_line)
            return
        disagreement = step_disagreement(got, expected, self.bundle.dtype)
        if disagreement is not None:
            self.step = self.cached_step
            log.warning("the compiled decode step disagrees with the eager one (%s); decoding eagerly", disagreement)
            return
        log.info("decode step compiled%s and checked in %.1f s", " with CUDA graphs" if on_cuda else "",
                 time.perf_counter() - started)

    @property
    def step_compiled(self) -> bool:
        return self.step != self.cached_step

    @torch.inference_mode()
    def decode(
        self,
        batch,
        settings: DecodeSettings,
        *,
        deadline: Optional[float] = None,
        cancelled: Optional[threading.Event] = None,
        oracle_latents: Optional[torch.Tensor] = None,
        engine: Optional["BatchEngine"] = None,
        on_event: Optional[Callable[[str, dict], None]] = None,
    ) -> DecodeOutput:
        """``deadline`` / ``cancelled`` (``planner.interface.check_deadline``) are checked before every decode step and,
        during the prefill, before every vision block and decoder layer (``checked_between_layers``).
        ``oracle_latents`` [M, K, d]: mode ``oracle``'s ground-truth latents, one per thought in order.
        ``engine``: decode in its batch (``planner.batching``) rather than alone; the output is the same.
        ``on_event(name, data)``: called on the decoding thread as the trace grows (``DecodeRun._emit_text``)."""
        check = functools.partial(check_deadline, deadline, cancelled)
        run = DecodeRun(self, batch, settings, check, oracle_latents, engine, on_event)
        try:
            return run.run()
        finally:
            run.seq.close()  # a batched sequence leaves the batch however the request ended


# How far the compiled step's states and logits may be from the eager step's (norm-wise relative error): a few units
# of the weights' rounding (float32 eps 1.2e-7, float16 9.8e-4, bfloat16 7.8e-3), which reordered and fused
# reductions accumulate over the layers. float32 keeps the margin of the former 1e-4 absolute check.
STEP_RTOL = {torch.float32: 1e-4, torch.float16: 5e-3, torch.bfloat16: 4e-2}


def step_disagreement(got, expected, dtype: torch.dtype) -> Optional[str]:
    """None when the compiled step agrees with the eager one, else what differs.

    ``got`` / ``expected``: per feed, (last-layer states [n, d], next-token logits [V]). They agree when every
    state and logit row is within ``STEP_RTOL[dtype]`` (norm-wise) and every greedy token is the same, unless the
    eager logits of the two tokens tie within that tolerance of the greedy logit (bf16 logits of a random model
    often do; either token is then a greedy choice).
    """
    rtol = STEP_RTOL.get(dtype, STEP_RTOL[torch.bfloat16])
    for index, ((hidden, logits), (hidden_ref, logits_ref)) in enumerate(zip(got, expected, strict=True)):
        for what, value, reference in (("states", hidden, hidden_ref), ("logits", logits, logits_ref)):
            if value.shape != reference.shape:
                return f"feed {index}: {what} of shape {tuple(value.shape)}, expected {tuple(reference.shape)}"
            error = float((value.double() - reference.double()).norm() / reference.double().norm().clamp_min(1e-30))
            if not error <= rtol:  # also catches NaN
                return f"feed {index}: {what} off by {error:.2e} (relative), more than {rtol:g} for {dtype}"
        chosen, greedy = int(torch.argmax(logits)), int(torch.argmax(logits_ref))
        margin = float(logits_ref[greedy] - logits_ref[chosen])
        if chosen != greedy and margin > rtol * abs(float(logits_ref[greedy])):
            return f"feed {index}: greedy token {chosen}, eager {greedy} ({margin:.3g} higher)"
    return None


