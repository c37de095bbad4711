"""The manual decode loop: prefill with the image, then one forward per token or per visual thought.

A visual thought is ``<|vt_start|> <|vt_pad|> x K <|vt_end|>``. Its pads have fixed input embeddings, so once the
model samples ``<|vt_start|>`` the whole span is known and is fed as ONE chunk in one forward. The last-layer
(post-norm) hidden states at the K pads are the latent visual state H (K x d); their keys and values stay in the
KV cache, so every later token attends to them. The logits at ``<|vt_end|>`` give the next text token.

Positions: the prompt's M-RoPE positions come from ``get_rope_index`` (image tokens get 3-D grid positions); every
generated token, visual-thought tokens included, is text: position ``t + rope_delta`` on all three axes, where
``rope_delta`` = (max prompt position + 1) - prompt length. Explicit positions keep the loop independent of the
attention-mask path of ``Qwen3VLModel``, and the delta is kept per request rather than on the shared model (the
model's own ``rope_deltas`` attribute would race between concurrent requests).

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
``<|vt_start|>`` is masked. The ``text`` prompt
style masks the visual-thought and think tokens. ``max_reasoning_tokens`` bounds the reasoning section: when it is
spent the runtime closes it (``</think><answer>\\n``, or ``\\nAnswer:\\n`` for the text style) and the model writes
the answer. ``max_new_tokens`` bounds everything (finish_reason ``length``).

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

The KV cache is transformers' ``StaticCache``: preallocated slots written in place, not tensors concatenated at every
step. Slots past the fed tokens are padding; the prefill masks them causally, and the cached step attends through
``CachedSequence.filled``. Every forward attends over all allocated slots, so the cache starts with
room for the prompt and an allotment of generated tokens and doubles the allotment when it fills. ``always``
mode's rewind is a crop. A compiled step sees fixed shapes but the cache length, which is marked dynamic.

Shapes: L = prompt length, n = tokens in one chunk, S = allocated cache slots (L + allotment), d = hidden size,
h = head size, V = vocabulary rows.
"""

from __future__ import annotations

import bisect
import functools
import logging
import secrets
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Iterator, Optional
from typing import Sequence

import torch
from PIL import Image
from tokenizers.decoders import DecodeStream
from transformers import StaticCache

from .grammar import ANSWER_CLOSE, ANSWER_OPEN, THINK_CLOSE, THINK_OPEN, PromptStyle, settled_length, split_output
from .grammar import STEP_MARK  # the grammar's own step marker, so runtime and parser agree
from .interface import check_deadline
from .modeling import ModelLoadError, PlannerModel, single_token_id

if TYPE_CHECKING:
    from .batching import BatchEngine

log = logging.getLogger(__name__)

Mode = str  # "adaptive" | "always" | "oracle" | "never"
ONE_PER_STEP_MODES = ("always", "oracle")  # every step carries exactly one visual thought
# RoPE variants whose frequencies depend on the longest position of each call: a cached step and a full forward
# would rotate the same position differently, so the cache would not be the teacher-forced pass.
_LENGTH_DEPENDENT_ROPE = ("dynamic", "longrope")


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
        ``on_event(name, data)``: called on the decoding thread as the trace grows (``_Run._emit``)."""
        check = functools.partial(check_deadline, deadline, cancelled)
        run = _Run(self, batch, settings, check, oracle_latents, engine, on_event)
        try:
            return run.run()
        finally:
            run.seq.close()  # a batched sequence leaves the batch however the request ended


@contextmanager
def checked_between_layers(model, check: Callable[[], None]) -> Iterator[None]:
    """Run ``check`` before each vision block and decoder layer of ``model`` while the block is open, so that a long
    prefill (it is one forward) stops at the next layer once the request's deadline passes or it is cancelled: the
    exception ``check`` raises leaves the forward, and the half-filled cache is dropped with the request.

    Hooks rather than a chunked prefill: the prefill stays the model's own forward (M-RoPE grid positions, DeepStack),
    and a stop costs at most one layer's share of it (1/36 of a prefill on the 8B; 1/2 on the 2-layer tiny model).
    They are removed before decoding, so a compiled step never sees them."""
    layers = [*model.model.visual.blocks, *model.model.language_model.layers]
    # Only this thread's forwards: other requests' prefills and the batch's steps run the same layers meanwhile.
    owner = threading.get_ident()

    def hook(module, args) -> None:
        if threading.get_ident() == owner:
            check()

    handles = [layer.register_forward_pre_hook(hook) for layer in layers]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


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


class CachedSequence:
    """One request's KV cache: the prompt prefilled with the image, then tokens and chunks fed through the cache.

    ``capacity``: how many tokens may be fed after the prompt. The cache is allocated for the prompt plus an
    ``allotment`` of them and doubles the allotment when it fills, since every forward attends over all allocated
    slots (the padding ones masked): a 300-token plan under a 1024-token budget does not pay for 1024.
    ``logits`` [V] (float32) always holds the next-token logits after the last fed position.
    """

    def __init__(self, decoder: Decoder, batch, capacity: int, *, allotment: int = 256):
        model = decoder.model
        self.decoder = decoder
        input_ids = batch["input_ids"]  # [1, L]
        position_ids, rope_delta = model.model.get_rope_index(
            input_ids, batch["mm_token_type_ids"], batch["image_grid_thw"]
        )  # [3, 1, L], [1, 1]
        self.prompt_length = self.length = input_ids.shape[1]
        self.max_length = self.length + capacity
        self.cache, self.filled = self._allocate(self.length + min(capacity, allotment))
        out = model.model(
            input_ids=input_ids,
            attention_mask=batch.get("attention_mask"),
            pixel_values=batch["pixel_values"],
            image_grid_thw=batch["image_grid_thw"],
            mm_token_type_ids=batch["mm_token_type_ids"],
            position_ids=position_ids,
            cache=self.cache,
            use_cache=True,
        )
        hidden = out.last_hidden_state  # [1, L, d]
        # Every generated token is text: position t + rope_delta on all three M-RoPE axes. [3, 1, capacity]
        positions = (torch.arange(self.length, self.max_length, device=input_ids.device) + rope_delta[0]).view(
            1, 1, -1
        ).expand(3, 1, -1)
        # Their rotary embeddings, by the model's own rotary module, once per request: cos, sin [capacity, 1, h],
        # so that a feed's [n, 1, h] slice has the same strides whatever the capacity (a compiled step checks).
        cos, sin = decoder.language_model.rotary_emb(hidden, positions)  # [1, capacity, h]
        self.cos, self.sin = cos.view(-1, 1, cos.shape[-1]), sin.view(-1, 1, sin.shape[-1])
        self.logits: Optional[torch.Tensor] = decoder.lm_head(hidden[0, -1]).float()  # [V]
        self._mark_length_dynamic()

    def _allocate(self, slots: int) -> tuple[StaticCache, torch.Tensor]:
        """An empty cache of S = ``slots`` and the mask of its slots holding fed tokens [1, 1, 1, S], with the
        ones fed so far marked (a one-token query attends to exactly those)."""
        cache = StaticCache(config=self.decoder.model.config.text_config, max_cache_len=slots)
        filled = torch.zeros(1, 1, 1, slots, dtype=torch.bool, device=self.decoder.bundle.device)
        filled[..., : self.length] = True
        return cache, filled

    def _make_room(self, n: int) -> None:
        """Grow the cache (double its generated slots, at most to ``max_length``) when n more tokens do not fit."""
        if self.length + n > self.max_length:
            raise ValueError(f"this sequence holds {self.max_length} tokens; {self.length} are in, {n} more do not fit")
        if self.length + n <= self.filled.shape[-1]:
            return
        allotment = max(2 * (self.filled.shape[-1] - self.prompt_length), self.length + n - self.prompt_length)
        cache, filled = self._allocate(min(self.prompt_length + allotment, self.max_length))
        for layer_idx, layer in enumerate(self.cache.layers):
            cache.update(layer.keys[:, :, : self.length], layer.values[:, :, : self.length], layer_idx)
        self.cache, self.filled = cache, filled
        self._mark_length_dynamic()

    def _mark_length_dynamic(self) -> None:
        """Tell torch.compile that the cache length varies (dim 2 of keys and values, dim 3 of ``filled``): one
        compiled step then serves every request and every growth, and never recompiles for a new length."""
        for layer in self.cache.layers:
            torch._dynamo.mark_dynamic(layer.keys, 2)
            torch._dynamo.mark_dynamic(layer.values, 2)
        torch._dynamo.mark_dynamic(self.filled, 3)

    def feed(self, ids: list[int], *, pad_inputs: Optional[torch.Tensor] = None) -> torch.Tensor:
        """One forward over ``ids`` (n tokens); returns their last-layer hidden states [n, d].

        ``pad_inputs`` [K, d]: the input embeddings of the chunk's ``<|vt_pad|>`` positions, in order (Z of a
        thought), instead of the pad token's embedding.
        """
        n = len(ids)
        self._make_room(n)
        at = self.length - self.prompt_length  # index of the first of them among the generated positions
        chunk = torch.tensor([ids], dtype=torch.long, device=self.filled.device)  # [1, n]
        embeds = self.decoder.language_model.embed_tokens(chunk)  # [1, n, d]
        if pad_inputs is not None:
            pads = chunk[0] == self.decoder.vt.pad  # [n]
            if int(pads.sum()) != pad_inputs.shape[0]:
                raise ValueError(f"{int(pads.sum())} pads in the chunk but {pad_inputs.shape[0]} pad inputs")
            embeds = embeds.clone()
            embeds[0, pads] = pad_inputs.to(embeds.dtype)
        self.filled[..., self.length : self.length + n] = True
        if n == 1:
            mask = self.filled  # [1, 1, 1, S]: one query attends to every filled slot, its own included
        else:
            mask = self.filled.expand(1, 1, n, -1).clone()  # [1, 1, n, S]
            mask[..., self.length : self.length + n] = torch.ones(n, n, dtype=torch.bool, device=mask.device).tril()
            torch._dynamo.mark_dynamic(mask, 3)
        cos = self.cos[at : at + n].transpose(0, 1)  # [1, n, h]
        sin = self.sin[at : at + n].transpose(0, 1)
        step = self.decoder.step if self.decoder.compiled_shape(n) else self.decoder.cached_step
        hidden, logits = step(embeds, cos, sin, mask, self.cache)  # [1, n, d], [1, V]
        self.logits = logits[0].float()
        self.length += n
        return hidden[0]

    def rewind(self, n: int) -> None:
        """Forget the last n fed tokens (their keys and values); the next ``feed`` continues from there."""
        if n:
            self.cache.crop(-n)
            self.length -= n
            self.filled[..., self.length : self.length + n] = False
            self.logits = None

    def close(self) -> None:
        """Nothing to give back: the cache goes with the request (``BatchedSequence.close`` leaves a batch)."""


class _Run:
    """One request's decoding: sampling, the mode policy, the reasoning budget and the step tracking."""

    def __init__(self, decoder: Decoder, batch, settings: DecodeSettings, check: Callable[[], None],
                 oracle_latents: Optional[torch.Tensor] = None, engine: Optional["BatchEngine"] = None,
                 on_event: Optional[Callable[[str, dict], None]] = None):
        self.d = decoder
        self.on_event = on_event
        self.emitted = 0  # chars of the trace the listener has been given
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
        if self.on_event is not None and len(self.text) > self.emitted:
            self.on_event("trace", {"offset": self.emitted, "text": self.text[self.emitted :],
                                    "settled": self._settled()})
            self.emitted = len(self.text)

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
        self.emitted = min(self.emitted, len(self.text))  # the next text given starts where the trace now ends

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
