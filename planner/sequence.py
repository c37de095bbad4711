"""One request's KV cache: its prefill with the image, then the tokens and visual-thought chunks it feeds.

Positions: the prompt's M-RoPE positions come from ``get_rope_index`` (image tokens get 3-D grid positions); every
generated token, visual-thought tokens included, is text: position ``t + rope_delta`` on all three axes, where
``rope_delta`` = (max prompt position + 1) - prompt length. Explicit positions keep the loop independent of the
attention-mask path of ``Qwen3VLModel``, and the delta is kept per request rather than on the shared model (the
model's own ``rope_deltas`` attribute would race between concurrent requests).

The cache is transformers' ``StaticCache``: preallocated slots written in place, not tensors concatenated at every
step. Slots past the fed tokens are padding; the prefill masks them causally, and the cached step attends through
``CachedSequence.filled``. Every forward attends over all allocated slots, so the cache starts with room for the
prompt and an allotment of generated tokens and doubles the allotment when it fills. ``always`` mode's rewind is a
crop. A compiled step sees fixed shapes but the cache length, which is marked dynamic. Requests decoded together
share one cache instead (``planner.batching.BatchedSequence``, the same interface).

Shapes: L = prompt length, n = tokens in one chunk, S = allocated cache slots (L + allotment), d = hidden size,
h = head size, V = vocabulary rows.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING, Callable, Iterator, Optional

import torch
from transformers import StaticCache

if TYPE_CHECKING:
    from .decoding import Decoder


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
        check_feed(self, ids, self.decoder.vt.pad, pad_inputs)
        n = len(ids)
        self._make_room(n)
        at = self.length - self.prompt_length  # index of the first of them among the generated positions
        chunk = torch.tensor([ids], dtype=torch.long, device=self.filled.device)  # [1, n]
        embeds = self.decoder.language_model.embed_tokens(chunk)  # [1, n, d]
        if pad_inputs is not None:
            pads = chunk[0] == self.decoder.vt.pad  # [n]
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


def check_feed(sequence, ids: list[int], pad_id: int, pad_inputs: Optional[torch.Tensor]) -> None:
    """What every kind of sequence refuses before a forward: a feed past its capacity (``length`` of
    ``max_length`` tokens in), and pad inputs [K, d] that are not one per ``<|vt_pad|>`` of the feed."""
    if sequence.length + len(ids) > sequence.max_length:
        raise ValueError(f"this sequence holds {sequence.max_length} tokens; {sequence.length} are in, "
                         f"{len(ids)} more do not fit")
    if pad_inputs is not None:
        pads = sum(token == pad_id for token in ids)
        if pads != pad_inputs.shape[0]:
            raise ValueError(f"{pads} pads in the chunk but {pad_inputs.shape[0]} pad inputs")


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
