"""The curriculum (seed §3.3): stages run in order, each a supervised fine-tune that starts from the weights the
previous stage ended with. Read top to bottom: the run, then one stage, then the pieces they use.

Run folder (``out``)::

    planner.json  adapter/ | base/  f_phi.safetensors   the final checkpoint; planner.json is written last
    base/                      a LoRA run's local base model (hard-linked copy), so the folder stands alone
    run/config.json            the settings the run was started with (a resumed run must match them)
    run/metrics.jsonl          one line per optimizer step: the loss components, lr, grad norm, tokens/s
    run/checks.jsonl           one line per finished stage: its offline evaluation and alignment probe ([checks])
    run/visual_targets/        the Z_gt cache (unless visual_targets_cache points elsewhere)
    run/stages/<i>-<name>/     each finished stage, itself a servable checkpoint (renamed into place when complete)
    run/stages/<i>-<name>.resume/step-<n>/   the newest resumable state of an unfinished stage

Several processes (GPUs, machines): ``torchrun --nproc-per-node N -m training curriculum --config ...`` (or
``accelerate launch``) trains data-parallel with the same global batch (``batch_size x grad_accum``) and the same
micro-batches as one process: the ``grad_accum`` micro-batches of an optimizer step are shared out among the
processes (``grad_accum`` must be a multiple of their number), each weighs its losses by world / grad_accum, and
DDP's average of the gradients is then exactly one process's sum over all of them. The loss trajectory is one
process's up to float rounding (tests/test_training_ddp.py: 2 processes on gloo within 1e-5), and a run resumes
under any number of processes.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import shutil
import signal
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import torch
from accelerate import Accelerator
from pydantic import ValidationError
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm
from transformers import get_cosine_schedule_with_warmup

from planner.manifest import Manifest, write_hashes

from .checks import run_stage_checks
from .collator import Collator
from .config import StageConfig, TrainConfig
from .data import TrainingExample, load_examples, restatement_of
from .metrics import COMPONENTS, MetricsLog, read_metrics, stage_summary
from .model import (
    ADAPTER_DIR,
    BASE_DIR,
    F_PHI_FILE,
    BaseSource,
    CurriculumModel,
    Trainee,
    is_vision_tower_weight,
    link_or_copy_tree,
    load_trainee,
    resolve_base,
    resolve_device,
    resolve_dtype,
    save_stage_result,
)
from .resume import latest_state, load_state, save_state
from .targets import build_visual_targets

log = logging.getLogger("training")
# Settings a resumed run may change: they do not change what is computed.
RESUMABLE_CHANGES = ("num_workers", "save_every", "device", "torch_threads")


class TrainingError(RuntimeError):
    """A run that cannot go on as asked, with the reason and what to do."""


class TrainingInterrupted(RuntimeError):
    """SIGINT/SIGTERM: the stage saved its state at the step boundary; running the command again resumes."""


@dataclass(frozen=True)
class RunLayout:
    out: Path

    @property
    def run(self) -> Path:
        return self.out / "run"

    @property
    def config_file(self) -> Path:
        return self.run / "config.json"

    @property
    def metrics_file(self) -> Path:
        return self.run / "metrics.jsonl"

    @property
    def checks_file(self) -> Path:
        return self.run / "checks.jsonl"

    def stage_dir(self, index: int, stage: StageConfig) -> Path:
        return self.run / "stages" / f"{index}-{stage.name}"

    def resume_dir(self, index: int, stage: StageConfig) -> Path:
        return self.run / "stages" / f"{index}-{stage.name}.resume"


# ================================================================================================================
# The run


def run_curriculum(
    config: TrainConfig,
    *,
    only_stage: Optional[int] = None,
    skip_stages: Sequence[int] = (),
    progress: bool = True,
) -> Optional[Path]:
    """Train every enabled stage that is not finished yet (or only stage ``only_stage``, 1-based), then write the
    final checkpoint into ``config.out`` once the last enabled stage is finished. Returns its folder, or None."""
    if config.torch_threads is not None:
        torch.set_num_threads(config.torch_threads)
    accelerator = Accelerator(cpu=resolve_device(config.device).type == "cpu")
    if config.optim.grad_accum % accelerator.num_processes:
        raise TrainingError(
            f"optim.grad_accum ({config.optim.grad_accum}) must be a multiple of the number of processes "
            f"({accelerator.num_processes}): each optimizer step's micro-batches are shared out among them, so that "
            "the global batch stays batch_size x grad_accum"
        )
    layout = RunLayout(config.out_dir)
    stages = [(i, s) for i, s in enumerate(config.stages, start=1) if s.enabled and i not in set(skip_stages)]
    if not stages:
        raise TrainingError("every stage is disabled or skipped")
    if only_stage is not None and only_stage not in [i for i, _ in stages]:
        known = ", ".join(f"{i} ({s.name})" for i, s in stages)
        raise TrainingError(f"--stage {only_stage} is not an enabled stage; enabled: {known}")

    _check_or_write_run_config(layout, config, write=accelerator.is_main_process)  # every process fails alike
    if accelerator.is_main_process:
        _remove_leftovers(layout, [(i, s) for i, s in enumerate(config.stages, start=1)])
    base = resolve_base(config.base_model, config.num_latent_tokens)
    if accelerator.is_main_process:
        _copy_local_base(layout, base, config)
    accelerator.wait_for_everyone()
    base = _run_base(layout, base, config)

    # Every dataset a stage will train on is read and checked now, so a bad one fails before hours of training.
    to_train = [(i, s) for i, s in stages if (only_stage is None or i == only_stage) and not layout.stage_dir(i, s).is_dir()]
    examples = {i: load_examples(config.stage_data(s), prompt_style=config.prompt_style, k=config.num_latent_tokens)
                for i, s in to_train}
    for _, s in to_train:
        restatement_of(config.stage_data(s))  # a stage mixing restated and plain traces fails now, not at its save

    metrics = MetricsLog(layout.metrics_file, layout.run / "tensorboard") if accelerator.is_main_process else None
    previous: Optional[Path] = None  # the finished result the next stage starts from
    try:
        for index, stage in stages:
            result = layout.stage_dir(index, stage)
            if index in examples:
                if previous is not None and not previous.is_dir():
                    raise TrainingError(
                        f"stage {index} ({stage.name}) starts from {previous}, which is not trained yet; run that "
                        "stage first, or skip it with --skip-stage"
                    )
                train_stage(config, index, stage, examples[index], base, previous, layout, accelerator, metrics,
                            progress)
            elif only_stage is None or index == only_stage:
                log.info("stage %d (%s) is already finished: %s", index, stage.name, result)
            if accelerator.is_main_process and result.is_dir():
                run_stage_checks(config, stage.name, result, layout.checks_file)  # once per stage
            accelerator.wait_for_everyone()
            previous = result
    finally:
        if metrics is not None:
            metrics.close()

    last_index, last_stage = stages[-1]
    final_source = layout.stage_dir(last_index, last_stage)
    if not final_source.is_dir():
        return None
    if accelerator.is_main_process:
        write_final_checkpoint(layout, final_source, config, base)
    accelerator.wait_for_everyone()
    return layout.out


# ================================================================================================================
# One stage


def train_stage(
    config: TrainConfig,
    index: int,
    stage: StageConfig,
    examples: list[TrainingExample],
    base: BaseSource,
    start_from: Optional[Path],
    layout: RunLayout,
    accelerator: Accelerator,
    metrics: Optional[MetricsLog],
    progress: bool,
) -> Path:
    device = accelerator.device
    dtype = resolve_dtype(config.dtype, device)
    k = config.num_latent_tokens
    main = accelerator.is_main_process
    log.info("stage %d (%s): from %s", index, stage.name, start_from or base.model_ref)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    # ---- model, data, visual targets -----------------------------------------------------------------------------
    torch.manual_seed(config.seed + index)  # new LoRA / f_phi weights
    trainee = load_trainee(config, base, start_from=start_from, device=device, dtype=dtype)
    visual_targets = None
    if stage.needs_visual_targets:
        visual_targets = _visual_targets(config, trainee, examples, accelerator)
    collator = Collator(trainee.processor, trainee.vt_ids, k=k, prompt_style=config.prompt_style,
                        prompt_template=config.prompt_template,
                        visual_target=visual_targets)

    # ---- what trains, how fast, for how long ---------------------------------------------------------------------
    trains_f_phi = stage.lambda_vis > 0  # Stage 1 leaves f_phi as it is
    trainee.f_phi.requires_grad_(trains_f_phi)
    named_parameters = trainee.language_model_parameters()
    if trains_f_phi:
        named_parameters += [(f"f_phi.{n}", p) for n, p in trainee.f_phi.named_parameters()]
    parameters = [p for _, p in named_parameters]
    optim = config.optim
    optimizer = torch.optim.AdamW(
        parameter_groups(named_parameters, config.stage_lr(stage), optim.vision_tower_lr),
        betas=(optim.beta1, optim.beta2), weight_decay=optim.weight_decay,
    )
    world = accelerator.num_processes
    local_accum = optim.grad_accum // world  # this process's micro-batches of each optimizer step
    examples_per_step = optim.batch_size * optim.grad_accum
    total_steps = config.stage_max_steps(stage) or math.ceil(config.stage_epochs(stage) * len(examples) / examples_per_step)
    scheduler = get_cosine_schedule_with_warmup(optimizer, math.ceil(optim.warmup_ratio * total_steps), total_steps)

    # ---- resume --------------------------------------------------------------------------------------------------
    step = 0
    resume_dir = layout.resume_dir(index, stage)
    state = latest_state(resume_dir)
    if state is not None:
        saved = load_state(state, named_parameters, optimizer, scheduler)
        if saved["total_steps"] != total_steps:
            raise TrainingError(f"{state} was saved by a run of {saved['total_steps']} steps, this one has {total_steps}")
        step = saved["step"]
        log.info("stage %d (%s): resuming after step %d of %d", index, stage.name, step, total_steps)
    if metrics is not None:
        metrics.rewind(stage.name, step)

    # ---- the loop ------------------------------------------------------------------------------------------------
    module = accelerator.prepare(CurriculumModel(trainee.qwen, trainee.f_phi, trainee.vt_ids, k, config.latent_feedback))
    module.train()
    schedule = micro_batch_schedule(
        len(examples), batch_size=optim.batch_size, world=world, rank=accelerator.process_index,
        seed=config.seed + 1000 * index, count=total_steps * optim.grad_accum,
    )
    if config.num_workers:
        os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")  # the workers are forked after the tokenizer ran
    loader = DataLoader(
        MicroBatches(examples, schedule[step * local_accum :]),
        batch_size=None, collate_fn=collator, num_workers=config.num_workers,
    )
    batches = iter(loader)
    bar = tqdm(total=total_steps, initial=step, desc=f"stage {index} {stage.name}", disable=not (progress and main),
               dynamic_ncols=True)
    stop = StopRequest()
    with stop:
        while step < total_steps:
            started = time.perf_counter()
            sums = torch.zeros(len(COMPONENTS) + 2, device=device)  # components, tokens, supervised tokens
            for micro in range(local_accum):
                batch = _to_device(next(batches), device)
                last = micro == local_accum - 1
                with nullcontext() if last else accelerator.no_sync(module):  # gradients are reduced once a step
                    parts = module(batch, inject=stage.inject_targets, align=trains_f_phi)
                    loss = parts["ce_plan"] + stage.lambda_trace * parts["ce_trace"] + stage.lambda_vis * parts["l_vis"]
                    # DDP averages over the processes: scaled by world, the step's gradient is the sum over all
                    # grad_accum micro-batches of loss / grad_accum, as in one process.
                    accelerator.backward(loss * (world / optim.grad_accum))
                sums[: len(COMPONENTS)] += torch.stack([parts[c].detach().float() for c in COMPONENTS]) / optim.grad_accum
                sums[-2] += batch["attention_mask"].sum()
                sums[-1] += (batch["labels"] != -100).sum()
            grad_norm = None
            if optim.max_grad_norm is not None:
                grad_norm = float(accelerator.clip_grad_norm_(parameters, optim.max_grad_norm))
            lr = scheduler.get_last_lr()[0]
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1

            means = accelerator.reduce(sums[: len(COMPONENTS)], "sum")  # each process summed its share / grad_accum
            tokens = accelerator.reduce(sums[len(COMPONENTS) :], "sum")
            elapsed = time.perf_counter() - started
            values = dict(zip(COMPONENTS, means.tolist()))
            record = {
                "stage": stage.name, "stage_index": index, "step": step, "total_steps": total_steps,
                "loss": values["ce_plan"] + stage.lambda_trace * values["ce_trace"] + stage.lambda_vis * values["l_vis"],
                **values, "lr": lr, "grad_norm": grad_norm,
                "tokens": int(tokens[0]), "supervised_tokens": int(tokens[1]), "step_s": elapsed,
                "tokens_per_s": float(tokens[0]) / elapsed, "time": time.time(),
            }
            if device.type == "cuda":
                record["max_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
            if not trains_f_phi:
                record["l_vis"] = None  # not computed: f_phi is not part of this stage
            if metrics is not None:
                metrics.write(record)
                bar.update(1)
                bar.set_postfix({c: f"{values[c]:.4f}" for c in COMPONENTS if record[c] is not None} | {"lr": f"{lr:.2e}"})

            interrupted = stop.agreed(accelerator)
            if step < total_steps and (step % config.save_every == 0 or interrupted):
                if main:
                    save_state(resume_dir, step, named_parameters, optimizer, scheduler,
                               {"stage": stage.name, "total_steps": total_steps})
                accelerator.wait_for_everyone()
            if interrupted and step < total_steps:
                bar.close()
                raise TrainingInterrupted(f"stage {index} ({stage.name}) stopped after step {step}; run again to resume")
    bar.close()

    # ---- the stage's result --------------------------------------------------------------------------------------
    result = layout.stage_dir(index, stage)
    if main:
        base_model_ref, processor_ref = _refs_from(result, base)
        save_stage_result(
            trainee, result, config=config, base_model_ref=base_model_ref, processor_ref=processor_ref,
            notes=f"stage {index} ({stage.name}) of run {config.name!r}: {total_steps} steps on "
                  + ", ".join(str(p) for p in config.stage_data(stage)),
            restatement=restatement_of(config.stage_data(stage)),
        )
        shutil.rmtree(resume_dir, ignore_errors=True)
        summary = stage_summary(read_metrics(layout.metrics_file), stage.name)
        log.info("stage %d (%s) finished: %s", index, stage.name, json.dumps(summary))
    accelerator.wait_for_everyone()
    accelerator.free_memory()  # the accelerator holds the prepared model; the next stage loads its own
    del module, trainee, optimizer
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return result


# ================================================================================================================
# The pieces


class MicroBatches(Dataset):
    """Item i is the list of examples of micro-batch i (the collator makes it a batch)."""

    def __init__(self, examples: Sequence[TrainingExample], schedule: list[list[int]]):
        self.examples = examples
        self.schedule = schedule

    def __len__(self) -> int:
        return len(self.schedule)

    def __getitem__(self, i: int) -> list[TrainingExample]:
        return [self.examples[j] for j in self.schedule[i]]


def micro_batch_schedule(n: int, *, batch_size: int, world: int, rank: int, seed: int, count: int) -> list[list[int]]:
    """This process's share of the first ``count`` micro-batches of example indices: micro-batch i goes to process
    i mod world.

    The examples are one endless stream of epochs, each a fresh seeded permutation; every micro-batch takes the next
    batch_size of them, whatever the number of processes. Deterministic, so a resumed stage sees exactly the batches
    the interrupted one would have, under any number of processes.
    """
    out: list[list[int]] = []
    stream: list[int] = []
    epoch = 0
    for _ in range(count):
        while len(stream) < batch_size:
            generator = torch.Generator().manual_seed(seed * 100_003 + epoch)
            stream += torch.randperm(n, generator=generator).tolist()
            epoch += 1
        out.append(stream[:batch_size])
        stream = stream[batch_size:]
    return out[rank::world]


def parameter_groups(
    named_parameters: Sequence[tuple[str, torch.nn.Parameter]], lr: float, vision_tower_lr: Optional[float]
) -> list[dict]:
    """AdamW's groups: everything at the stage's ``lr``; with ``vision_tower_lr``, the vision tower's weights (LoRA: its
    trained copy) in a second group at that rate. The cosine schedule scales each group's rate by the same factor."""
    if vision_tower_lr is None:
        return [{"params": [p for _, p in named_parameters], "lr": lr}]
    tower, rest = [], []
    for name, p in named_parameters:
        (tower if is_vision_tower_weight(name) else rest).append(p)
    if not tower:
        raise TrainingError("optim.vision_tower_lr is set but no vision-tower weight trains in this stage")
    return [{"params": rest, "lr": lr}, {"params": tower, "lr": vision_tower_lr}]


class StopRequest:
    """SIGINT / SIGTERM ask the loop to stop at the next step boundary (after saving); a second one stops at once."""

    def __init__(self):
        self.requested = False
        self._previous: dict = {}

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("stop requested: saving at the end of this step (again to stop at once)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False

    def agreed(self, accelerator: Accelerator) -> bool:
        """Every process stops at the same step when any was asked to."""
        if accelerator.num_processes == 1:
            return self.requested
        flag = torch.tensor(float(self.requested), device=accelerator.device)
        return bool(accelerator.reduce(flag, "sum") > 0)


def _visual_targets(config: TrainConfig, trainee: Trainee, examples, accelerator: Accelerator):
    paths = sorted({p for e in examples for p in e.thought_images})
    kwargs = dict(k=config.num_latent_tokens, size=config.visual_target_size, cache_dir=config.cache_dir)
    if accelerator.is_main_process:
        started = time.perf_counter()
        targets = build_visual_targets(trainee.qwen, trainee.processor, paths, encode=True, **kwargs)
        log.info("visual targets: %d images ready in %.1f s", len(targets), time.perf_counter() - started)
    accelerator.wait_for_everyone()
    if not accelerator.is_main_process:
        targets = build_visual_targets(trainee.qwen, trainee.processor, paths, encode=False, **kwargs)
    return targets


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _remove_leftovers(layout: RunLayout, stages) -> None:
    """Temp folders of an interrupted save, and resume states of stages that finished before they were removed."""
    folder = layout.run / "stages"
    if folder.is_dir():
        for path in folder.glob(".*.tmp*"):
            shutil.rmtree(path, ignore_errors=True)
    for index, stage in stages:
        if layout.stage_dir(index, stage).is_dir():
            shutil.rmtree(layout.resume_dir(index, stage), ignore_errors=True)


def _check_or_write_run_config(layout: RunLayout, config: TrainConfig, *, write: bool = True) -> None:
    """A run folder belongs to one config: resuming with other settings would mix two runs in one checkpoint.
    ``write``: record the config when the folder has none (the main process)."""
    current = config.model_dump(mode="json")
    if layout.config_file.is_file():
        started = json.loads(layout.config_file.read_text())
        try:  # a run started before a key existed compares as its default, so adding a setting does not orphan runs
            started = TrainConfig.model_validate(started).model_dump(mode="json")
        except ValidationError:
            pass  # a key this version does not know: it is named among the differences below
        changed = sorted(k for k in set(started) | set(current)
                         if k not in RESUMABLE_CHANGES and started.get(k) != current.get(k))
        if changed:
            raise TrainingError(
                f"{layout.out} holds a run started with other settings ({', '.join(changed)} differ); resume it with "
                "the same config, or give another --out"
            )
        return
    if not write:
        return
    layout.run.mkdir(parents=True, exist_ok=True)
    tmp = layout.config_file.with_name(".config.json.tmp")
    tmp.write_text(json.dumps(current, indent=2) + "\n")
    os.replace(tmp, layout.config_file)


def _base_copies(layout: RunLayout, base: BaseSource, config: TrainConfig) -> dict[str, tuple[str, Path]]:
    """A LoRA run copies a local base model (and a separate processor) into the run folder so its checkpoint stands
    alone; a hub id stays a hub id. A full fine-tune saves its own base in every stage result instead."""
    if config.full_finetune or not base.local:
        return {}
    copies = {"model_ref": (base.model_ref, layout.out / BASE_DIR)}
    separate = Path(base.processor_ref).resolve() != Path(base.model_ref).resolve()
    copies["processor_ref"] = (base.processor_ref, layout.out / ("processor" if separate else BASE_DIR))
    return copies


def _copy_local_base(layout: RunLayout, base: BaseSource, config: TrainConfig) -> None:
    for src, dst in _base_copies(layout, base, config).values():
        if not dst.is_dir():
            tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}")
            shutil.rmtree(tmp, ignore_errors=True)
            link_or_copy_tree(Path(src), tmp)
            tmp.rename(dst)


def _run_base(layout: RunLayout, base: BaseSource, config: TrainConfig) -> BaseSource:
    """The base as the run uses it: its copies in the run folder, when it made them."""
    copies = _base_copies(layout, base, config)
    if not copies:
        return base
    refs = {field: str(dst.resolve()) for field, (_, dst) in copies.items()}
    return BaseSource(model_ref=refs["model_ref"], processor_ref=refs["processor_ref"], f_phi=base.f_phi)


def _refs_from(folder: Path, base: BaseSource) -> tuple[str, Optional[str]]:
    """(base_model, processor) as a checkpoint in ``folder`` names them: relative paths to local folders, else hub
    ids; processor is None when it is the base model's own."""

    def ref(target: str) -> str:
        return os.path.relpath(Path(target).resolve(), folder.resolve()) if Path(target).is_dir() else target

    model = ref(base.model_ref)
    processor = ref(base.processor_ref)
    return model, (None if processor == model else processor)


def write_final_checkpoint(layout: RunLayout, source: Path, config: TrainConfig, base: BaseSource) -> Path:
    """The last stage's result, as the run folder's own checkpoint. planner.json goes first and comes back last, so
    the folder never looks complete while its weights are being replaced."""
    out = layout.out
    manifest = Manifest.load(source)
    (out / "planner.json").unlink(missing_ok=True)
    for name in (ADAPTER_DIR, BASE_DIR) if config.full_finetune else (ADAPTER_DIR,):
        if (source / name).is_dir():
            shutil.rmtree(out / name, ignore_errors=True)
            link_or_copy_tree(source / name, out / name)
    shutil.copy2(source / F_PHI_FILE, out / F_PHI_FILE)
    base_model, processor = (BASE_DIR, None) if config.full_finetune else _refs_from(out, base)
    final = manifest.model_copy(update={
        "base_model": base_model,
        "processor": processor,
        "notes": f"trained by `python -m training curriculum` (run {config.name!r}, stages: "
                 + ", ".join(s.name for s in config.stages if s.enabled) + ")",
    })
    final.save(out)
    write_hashes(out)
    return out
