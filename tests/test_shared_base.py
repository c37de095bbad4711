"""Adapters over a shared base (``--share-base``): the shipped apivot-tiny and text-tiny name one base folder; served
together they hold one copy of its weights, each adapter unmerged on a module tree of its own, and answer over real
HTTP what each answers with its adapter merged."""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
import pytest
import torch

from planner.modeling import SharedBases, load_planner_model, shared_copy

from test_server_common import plan_body, serve

ROOT = Path(__file__).resolve().parents[1]
APIVOT, TEXT = ROOT / "checkpoints" / "apivot-tiny", ROOT / "checkpoints" / "text-tiny"
BODY = dict(max_new_tokens=48)


def weight_storages(model: torch.nn.Module) -> dict[int, int]:
    """data_ptr -> bytes of every parameter a model computes with."""
    return {p.data_ptr(): p.numel() * p.element_size() for p in model.parameters()}


def models(server) -> dict[str, torch.nn.Module]:
    return {name: worker.planner.bundle.model for name, worker in server.app.state.service.workers.items()}


def test_shared_copy_shares_every_tensor_and_no_module():
    base = load_planner_model(APIVOT).model
    twin = shared_copy(base)
    assert weight_storages(twin) == weight_storages(base)
    assert twin.model.language_model.layers[0] is not base.model.language_model.layers[0]
    twin.model.language_model.layers[0].mlp.up_proj = torch.nn.Identity()  # a change to the copy's tree ...
    assert isinstance(base.model.language_model.layers[0].mlp.up_proj, torch.nn.Linear)  # ... stays out of the base


def test_shared_bases_load_a_base_once_per_folder_device_and_dtype():
    bases = SharedBases()
    first = load_planner_model(APIVOT, bases=bases)
    second = load_planner_model(TEXT, bases=bases)
    assert len(bases) == 1
    shared = set(weight_storages(first.model)) & set(weight_storages(second.model))
    base_layer = first.model.model.language_model.layers[0].self_attn.q_proj.base_layer.weight
    assert base_layer.data_ptr() in shared  # the base weight behind both planners' LoRA layer is one tensor
    assert second.model.model.language_model.layers[0].self_attn.q_proj.base_layer.weight is base_layer
    assert first.model.model.language_model.layers[0].self_attn.q_proj.lora_A["default"].weight.data_ptr() not in shared
    load_planner_model(APIVOT, bases=bases, dtype="bfloat16")
    assert len(bases) == 2  # another dtype is another base


@pytest.fixture(scope="module")
def servers():
    with serve(APIVOT, TEXT, share_base=True) as shared, serve(APIVOT, TEXT) as separate:
        yield shared, separate


def test_planners_on_a_shared_base_answer_what_they_answer_merged(servers):
    shared, separate = servers
    for planner in ("apivot-tiny", "text-tiny"):
        body = plan_body(planner=planner, **BODY)
        on_shared = httpx.post(shared.url + "/plan", json=body, timeout=120).json()
        on_own = httpx.post(separate.url + "/plan", json=body, timeout=120).json()
        assert on_shared["trace"] == on_own["trace"] and on_shared["usage"] == on_own["usage"], planner
        assert on_shared["checkpoint"] == on_own["checkpoint"]  # the same hash: the same checkpoint files


def test_concurrent_calls_to_two_adapters_on_one_base_do_not_mix(servers):
    shared, separate = servers
    bodies = [plan_body(planner=planner, seed=seed, temperature=0.9, **BODY)
              for seed in range(3) for planner in ("apivot-tiny", "text-tiny")]
    alone = [httpx.post(separate.url + "/plan", json=b, timeout=120).json()["trace"] for b in bodies]

    async def together():
        async with httpx.AsyncClient(base_url=shared.url, timeout=240) as client:
            return await asyncio.gather(*(client.post("/plan", json=b) for b in bodies))

    assert [r.json()["trace"] for r in asyncio.run(together())] == alone


def test_a_shared_base_holds_one_copy_of_the_base_weights(servers):
    shared, separate = servers
    (a, b), (own_a, own_b) = models(shared).values(), models(separate).values()
    base_bytes = sum(weight_storages(load_planner_model(APIVOT).model).values())  # the base, adapter merged
    in_both = sum(size for ptr, size in weight_storages(a).items() if ptr in weight_storages(b))
    assert in_both == base_bytes  # all of the base, once; each adapter's own tensors besides
    assert not set(weight_storages(own_a)) & set(weight_storages(own_b))  # merged: two copies, nothing in common
