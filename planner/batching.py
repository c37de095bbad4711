"""In-flight batching: the requests a planner is decoding share one forward per step.

Each request keeps its own policy (``planner.policy.DecodeRun``: mode, budgets, sampling, grammar tracking) on its own
thread, and its own prefill (the image, M-RoPE grid positions, DeepStack: the model's forward, batch 1). What it
shares is every later forward: its ``BatchedSequence`` hands each feed (a token, a visual thought's K + 2 tokens,
the close of the reasoning section) to the ``BatchEngine`` and waits; the sequence that hands in last runs them all
as one forward over one KV cache, on its own thread, and hands each its hidden states and logits (no engine thread:
a batch of one decodes with no hand-off). A request joins at the first step after its prefill and leaves the moment
it returns (finished, past its deadline, cancelled): it stops handing in feeds, so nothing else is needed for
cancellation; if the others were all waiting on it, one of them runs the step.

The cache (``BatchedCache``): keys and values of all rows in one tensor per layer, [B, H_kv, S, h], with one write
pointer ``end`` shared by the rows: a step writes its n positions at slots [end, end + n) of every row and moves
``end`` by n. Rows differ in length, so each row's tokens sit wherever they were written; ``filled`` [B, S] says
which slots hold a row's tokens, and the attention mask of a step is exactly that (plus causal within the step).
What differs between rows never needs a row of its own:

- feeds of different lengths in one step (a visual thought beside single tokens) are padded to the longest; a
  shorter feed's padding positions compute (causally, so they stay finite) and their slots stay unfilled;
- a rewind (``always`` mode taking a step marker back, the second forward of a ``projected`` thought) unmarks the
  row's last slots;
- positions are each row's own: its rotary tables come from its own prefill, so a token's position never depends on
  its slot (keys are rotated before they are cached);
- a new row's prompt keys are copied to the slots just before ``end``.

Unfilled slots (padding, rewinds, other rows' longer steps) are holes. When a step does not fit, the cache is laid
out again: each row's tokens copied, in order, to end at one new ``end``, so the holes go and S stays a small
multiple of the longest row. Attention runs over the slots from the oldest row's first token to ``end``.

A request's output does not depend on the batch: every row is computed from its own inputs, its own slots and its
own positions, and masked slots contribute nothing. Batched kernels may round differently from batch-1 ones (float
reductions in another order), so equality is of greedy traces, not of bits (tests/test_batching.py).

Shapes: B = rows of the batch (``max_batch_size``), S = slots, n = the step's longest feed, W = the slots attended
(from the oldest row's first to the step's last), d = hidden size, h = head size, V = vocabulary rows.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Optional

import torch

from .sequence import check_feed

log = logging.getLogger(__name__)

# Room a layout leaves after the longest row, so that a few hundred steps pass before the next one.
ALLOTMENT = 256


class BatchedCache:
    """Keys and values of B rows, [B, H_kv, S, h] per layer; the decoder layers write a step through ``update``."""

    def __init__(self, text_config, rows: int, slots: int, device: torch.device, dtype: torch.dtype):
        heads = text_config.num_key_value_heads
        head_dim = getattr(text_config, "head_dim", None) or text_config.hidden_size // text_config.num_attention_heads
        shape = (rows, heads, slots, head_dim)
        self.keys = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(text_config.num_hidden_layers)]
        self.values = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(text_config.num_hidden_layers)]
        self.slots = slots
        # The forward being run: its rows (``row_index`` [m], or None for rows [0, rows)) write slots [at, at + n)
        # and attend to slots [start, at + n).
        self.row_index: Optional[torch.Tensor] = None
        self.rows, self.start, self.at = rows, 0, 0

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, **_) -> tuple:
        n = key_states.shape[2]
        keys, values = self.keys[layer_idx], self.values[layer_idx]
        if self.row_index is None:  # a view of rows [0, rows)
            keys, values = keys[: self.rows], values[: self.rows]
            keys[:, :, self.at : self.at + n] = key_states
            values[:, :, self.at : self.at + n] = value_states
            return keys[:, :, self.start : self.at + n], values[:, :, self.start : self.at + n]
        rows = self.row_index  # some rows: written in place, read as a copy of their attended slots
        keys[rows, :, self.at : self.at + n] = key_states
        values[rows, :, self.at : self.at + n] = value_states
        return keys[rows, :, self.start : self.at + n], values[rows, :, self.start : self.at + n]


@dataclass
class _Feed:
    ids: list[int]
    pad_inputs: Optional[torch.Tensor]  # [K, d]: the pads' input embeddings, or None for the pad embedding


class BatchedSequence:
    """One request's view of the batch, with ``CachedSequence``'s interface: ``feed``, ``rewind``, ``logits``.

    Created by ``BatchEngine.open`` on the request's thread after its prefill; ``close`` leaves the batch."""

    def __init__(self, engine: "BatchEngine", prefilled):
        self.engine = engine
        self.prompt_length = self.length = prefilled.length
        self.max_length = prefilled.max_length
        self.cos, self.sin = prefilled.cos, prefilled.sin  # [capacity, 1, h]: positions of the generated tokens
        self.logits: Optional[torch.Tensor] = prefilled.logits  # [V]
        # The prompt's keys and values ([1, H_kv, L, h] per layer) until the engine copies them into its row.
        self.prompt_kv = [(layer.keys[:, :, : self.length], layer.values[:, :, : self.length])
                          for layer in prefilled.cache.layers]
        self.row: Optional[int] = None
        self.slots: list[int] = []  # the slot of each of its tokens, in order
        self.pending: Optional[_Feed] = None
        self.result: Optional[tuple] = None
        self.closed = False

    def feed(self, ids: list[int], *, pad_inputs: Optional[torch.Tensor] = None) -> torch.Tensor:
        """One step of the batch over ``ids`` (n tokens); returns their last-layer hidden states [n, d]."""
        check_feed(self, ids, self.engine.pad_id, pad_inputs)
        hidden, logits = self.engine.run_step(self, _Feed(list(ids), pad_inputs))
        self.logits = logits
        self.length += len(ids)
        return hidden

    def rewind(self, n: int) -> None:
        """Forget the last n fed tokens; their slots become holes."""
        if n:
            self.engine.unfill(self, n)
            self.length -= n
            self.logits = None

    def close(self) -> None:
        self.engine.leave(self)


class BatchEngine:
    """The batch of one planner: a step runs once every open sequence has handed in its feed."""

    def __init__(self, decoder, max_batch_size: int, *, allotment: int = ALLOTMENT):
        if max_batch_size < 1:
            raise ValueError(f"max_batch_size must be >= 1, got {max_batch_size}")
        self.decoder = decoder
        self.max_batch_size = max_batch_size
        self.allotment = allotment
        self.pad_id = decoder.vt.pad
        bundle = decoder.bundle
        self.device, self.dtype = bundle.device, bundle.dtype
        self.text_config = decoder.model.config.text_config
        self.cache = BatchedCache(self.text_config, max_batch_size, allotment, self.device, self.dtype)
        self.filled = torch.zeros(max_batch_size, self.cache.slots, dtype=torch.bool, device=self.device)  # [B, S]
        self.end = 0  # the shared write pointer
        # Each row's rotary embeddings by generated position, copied from its sequence's own at admission: [B, C, h].
        self.rope_cos = self.rope_sin = torch.zeros(max_batch_size, 1, 1, device=self.device, dtype=self.dtype)
        self.members: list[BatchedSequence] = []
        self.free_rows = list(range(max_batch_size))
        self.steps = 0  # forwards run (batches of any size); the benchmark reads it
        self.fed = 0  # sequence-steps fed (each member of each step)
        self.layouts = 0  # times the cache was laid out again
        self.split_steps = 0  # steps whose feeds differed in length (two forwards)
        self._cond = threading.Condition()
        self._closed = False

    # ---- the requests' side (their threads) ----------------------------------------------------------------------
    def open(self, prefilled) -> BatchedSequence:
        """A sequence for a request whose prefill (a ``CachedSequence``) just ran; it joins at the next step."""
        sequence = BatchedSequence(self, prefilled)
        with self._cond:
            if self._closed:
                raise RuntimeError("the batch engine is closed")
            if len(self.members) >= self.max_batch_size:
                raise RuntimeError(f"the batch holds {self.max_batch_size} sequences already")
            self.members.append(sequence)
        return sequence

    def run_step(self, sequence: BatchedSequence, feed: _Feed) -> tuple:
        """Hand in a feed and wait for its result. The last member to hand in runs the step, on its own thread (a
        batch of one runs its steps as it would alone, with no hand-off to another thread)."""
        with self._cond:
            if sequence.closed:
                raise RuntimeError("this sequence left the batch")
            sequence.pending, sequence.result = feed, None
            while sequence.result is None:
                if all(m.pending for m in self.members):
                    self._run_step()
                else:
                    self._cond.wait()
            result, sequence.result = sequence.result, None
        if isinstance(result, BaseException):
            raise RuntimeError(f"the batched step failed: {result}") from result
        return result

    def unfill(self, sequence: BatchedSequence, n: int) -> None:
        with self._cond:  # a step reads ``filled`` only while every member waits, this one included
            dropped, sequence.slots[-n:] = sequence.slots[-n:], []
            if sequence.row is not None:
                self.filled[sequence.row, dropped] = False

    def leave(self, sequence: BatchedSequence) -> None:
        with self._cond:
            if sequence.closed:
                return
            sequence.closed = True
            self.members.remove(sequence)
            if sequence.row is not None:
                self.filled[sequence.row] = False
                self.free_rows.append(sequence.row)
                self.free_rows.sort()
                sequence.row = None
            sequence.prompt_kv = []
            self._cond.notify_all()  # the others may all be waiting on this one: one of them runs the step

    def close(self) -> None:
        with self._cond:
            self._closed = True

    # ---- the step (on the thread of the member that handed in last, holding the lock) ------------------------------
    def _run_step(self) -> None:
        members = list(self.members)
        try:
            results = self._step(members)
        except Exception as exc:  # every member's request fails with it; the batch goes on
            log.exception("batched step failed")
            results = [exc] * len(members)
        for member, result in zip(members, results):
            member.pending, member.result = None, result
        self._cond.notify_all()

    def _step(self, members: list[BatchedSequence]) -> list[tuple]:
        """Every member's pending feed, at slots [end, end + n_b) of its row; returns (hidden [n_b, d], logits [V])
        per member.

        Feeds of one length run as one forward over the rows. When they differ (a visual thought beside single
        tokens), the first token of every feed runs over all rows, then the rest of the longer feeds over their rows
        only: two forwards rather than every row computing the longest feed (on the tiny model on a CPU a
        [8 rows, 18] forward costs 3x an [8, 1] one). Causal attention makes the split the same function.
        """
        n = max(len(m.pending.ids) for m in members)
        self._make_room(members, n)
        rows = max(m.row for m in members) + 1
        device = self.device
        lengths = [0] * rows  # tokens each row feeds (0: an idle row)
        at = [0] * rows  # index of each row's first fed token among its generated positions
        padded = [[self.pad_id] * n for _ in range(rows)]  # padding: any token computes, its slot stays unfilled
        for m in members:
            lengths[m.row], at[m.row] = len(m.pending.ids), m.length - m.prompt_length
            padded[m.row][: lengths[m.row]] = m.pending.ids
        ids = torch.tensor(padded, dtype=torch.long, device=device)  # [rows, n]
        embeds = self.decoder.language_model.embed_tokens(ids)  # [rows, n, d]
        for m in members:
            if m.pending.pad_inputs is not None:
                pads = ids[m.row] == self.pad_id
                pads[lengths[m.row] :] = False
                embeds[m.row, pads] = m.pending.pad_inputs.to(embeds.dtype)
        # Each row's rotary embeddings from its own table (idle rows' tables are zeros: finite, never read).
        offsets = torch.arange(n, device=device)
        index = (torch.tensor(at, device=device)[:, None] + offsets).clamp(max=self.rope_cos.shape[1] - 1)  # [rows, n]
        row_index = torch.arange(rows, device=device)[:, None]
        cos, sin = self.rope_cos[row_index, index], self.rope_sin[row_index, index]  # [rows, n, h]
        start = min(m.slots[0] for m in members)
        fed = torch.tensor(lengths, device=device)[:, None] > offsets  # [rows, n]: the slots that will hold tokens

        longer = [m for m in members if lengths[m.row] > 1]
        if len(longer) in (0, len(members)) or len({lengths[m.row] for m in members}) == 1:
            hidden = self._forward(None, rows, embeds, cos, sin, start, self.end)  # [rows, n, d]
            self.filled[:rows, self.end : self.end + n] = fed
            states = {m.row: hidden[m.row, : lengths[m.row]] for m in members}
        else:
            first = self._forward(None, rows, embeds[:, :1], cos[:, :1], sin[:, :1], start, self.end)  # [rows, 1, d]
            self.filled[:rows, self.end] = fed[:, 0]
            rest_rows = torch.tensor([m.row for m in longer], device=device)
            rest = self._forward(rest_rows, len(longer), embeds[rest_rows, 1:], cos[rest_rows, 1:], sin[rest_rows, 1:],
                                 start, self.end + 1)  # [longer, n - 1, d]
            self.filled[rest_rows, self.end + 1 : self.end + n] = fed[rest_rows, 1:]
            states = {m.row: first[m.row] for m in members}
            self.split_steps += 1
            for i, m in enumerate(longer):
                states[m.row] = torch.cat([first[m.row], rest[i, : lengths[m.row] - 1]])
        last = torch.stack([states[m.row][-1] for m in members])  # [members, d]
        logits = self.decoder.lm_head(last).float()  # [members, V]

        results = []
        for i, m in enumerate(members):
            m.slots.extend(range(self.end, self.end + lengths[m.row]))
            results.append((states[m.row], logits[i]))
        self.end += n
        self.steps += 1
        self.fed += len(members)
        return results

    def _forward(self, row_index: Optional[torch.Tensor], rows: int, embeds, cos, sin, start: int, at: int):
        """embeds, cos, sin [m, w, ...] of ``rows`` rows (``row_index``, or rows [0, rows) when None) through the
        decoder layers, written at slots [at, at + w), attending to each row's filled slots in [start, at) and
        causally within the w. Returns the last-layer (post-norm) hidden states [m, w, d]."""
        w = embeds.shape[1]
        filled = self.filled[:rows] if row_index is None else self.filled[row_index]
        mask = torch.empty(rows, 1, w, at + w - start, dtype=torch.bool, device=self.device)  # [m, 1, w, W]
        mask[:, 0, :, : at - start] = filled[:, None, start:at]
        mask[:, 0, :, at - start :] = torch.ones(w, w, dtype=torch.bool, device=self.device).tril()
        cache = self.cache
        cache.row_index, cache.rows, cache.start, cache.at = row_index, rows, start, at
        text_model = self.decoder.language_model
        hidden = embeds
        for layer in text_model.layers:
            hidden = layer(hidden, position_embeddings=(cos, sin), attention_mask=mask, cache=cache)
        return text_model.norm(hidden)

    def _make_room(self, members: list[BatchedSequence], n: int) -> None:
        """Give joining members their rows, and lay the cache out again when the step does not fit."""
        joining = [m for m in members if m.row is None]
        longest_prompt = max((m.prompt_length for m in joining), default=0)
        if self.end + n <= self.cache.slots and self.end >= longest_prompt:
            for m in joining:
                self._admit(m, self.end)
            return
        longest = max([len(m.slots) for m in members if m.row is not None] + [longest_prompt])
        self._layout(members, end=longest, slots=2 * (longest + n) + self.allotment)
        for m in joining:
            self._admit(m, self.end)

    def _admit(self, member: BatchedSequence, end: int) -> None:
        """Copy a joining member's prompt keys and values to slots [end - L, end) of a free row."""
        row = self.free_rows.pop(0)
        length = member.prompt_length
        for layer_idx, (keys, values) in enumerate(member.prompt_kv):
            self.cache.keys[layer_idx][row, :, end - length : end] = keys[0]
            self.cache.values[layer_idx][row, :, end - length : end] = values[0]
        self.filled[row] = False
        self.filled[row, end - length : end] = True
        cos, sin = member.cos[:, 0], member.sin[:, 0]  # [capacity, h]
        if cos.shape[0] > self.rope_cos.shape[1] or cos.shape[1] != self.rope_cos.shape[2]:
            size = (self.max_batch_size, max(cos.shape[0], self.rope_cos.shape[1]), cos.shape[1])
            grown_cos, grown_sin = torch.zeros(size, dtype=cos.dtype, device=self.device), torch.zeros(size, dtype=cos.dtype, device=self.device)
            if self.rope_cos.shape[2] == cos.shape[1]:
                grown_cos[:, : self.rope_cos.shape[1]], grown_sin[:, : self.rope_sin.shape[1]] = self.rope_cos, self.rope_sin
            self.rope_cos, self.rope_sin = grown_cos, grown_sin
        self.rope_cos[row, : cos.shape[0]], self.rope_sin[row, : sin.shape[0]] = cos, sin
        member.row, member.slots, member.prompt_kv = row, list(range(end - length, end)), []

    def _layout(self, members: list[BatchedSequence], *, end: int, slots: int) -> None:
        """A new cache of ``slots`` slots in which each row's tokens, in order, end at slot ``end``: no holes."""
        old_cache, old_filled = self.cache, self.filled
        self.cache = BatchedCache(self.text_config, self.max_batch_size, slots, self.device, self.dtype)
        self.filled = torch.zeros(self.max_batch_size, slots, dtype=torch.bool, device=self.device)
        for m in members:
            if m.row is None:
                continue
            source = torch.tensor(m.slots, dtype=torch.long, device=self.device)
            target = range(end - len(m.slots), end)
            for layer_idx in range(len(old_cache.keys)):
                self.cache.keys[layer_idx][m.row, :, target.start : target.stop] = old_cache.keys[layer_idx][m.row][:, source]
                self.cache.values[layer_idx][m.row, :, target.start : target.stop] = old_cache.values[layer_idx][m.row][:, source]
            self.filled[m.row, target.start : target.stop] = True
            m.slots = list(target)
        del old_filled
        self.end = end
        self.layouts += 1
        log.debug("batch cache laid out again: %d slots, end %d, %d rows", slots, end, len(members))
