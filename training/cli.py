"""``python -m training``: the curriculum and its visual-target cache.

    python -m training curriculum --config configs/tiny.toml
    python -m training curriculum --config configs/tiny.toml --stage 2 --data data/tiny-always --max-steps 5
    torchrun --nproc-per-node 8 -m training curriculum --config configs/qwen3-vl-8b.toml   (several GPUs)
    python -m training targets --config configs/qwen3-vl-8b.toml                    (encode Z_gt only)
    python -m training evaluate --checkpoint checkpoints/apivot-tiny --data data/dev/containment --limit 200
    python -m training probe --checkpoint checkpoints/apivot-tiny --data data/dev/containment-always --limit 100
    python -m training binding --checkpoint checkpoints/apivot-tiny --data data/dev/containment-id --limit 120
    python -m training placing --checkpoint checkpoints/apivot-tiny --data data/dev/containment-id --limit 120
    python -m training seeing --checkpoint checkpoints/tiny-base --data data/dev/containment-id-perception --limit 60

Exit codes: 0 done (or stages left for a later --stage), 2 a config, dataset or base model that cannot be used,
130 stopped by SIGINT/SIGTERM after saving (run the same command again to resume), 1 anything else.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, List, Optional, Sequence

import typer

app = typer.Typer(add_completion=False, help="The three-stage SFT curriculum of the APIVOT planner.")

ConfigOpt = Annotated[Path, typer.Option("--config", help="The run's TOML config (configs/NAME.toml).")]
DataOpt = Annotated[Optional[List[str]], typer.Option(help="Dataset folder for every stage (repeatable; overrides the config).")]
OutOpt = Annotated[Optional[str], typer.Option(help="Run folder; the final checkpoint is written there.")]
MaxStepsOpt = Annotated[Optional[int], typer.Option(help="Optimizer steps per stage (overrides epochs).")]
BaseOpt = Annotated[Optional[str], typer.Option(help="Base model: checkpoint folder, model folder or hub id.")]


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _config(config: Path, data, out, max_steps, base_model):
    from .config import ConfigError, apply_overrides, load_config

    try:
        return apply_overrides(load_config(config), data=data, out=out, max_steps=max_steps, base_model=base_model)
    except ConfigError as exc:
        _fail(str(exc))


@app.command()
def curriculum(
    config: ConfigOpt,
    stage: Annotated[Optional[int], typer.Option(help="Train only this stage (1-based); it starts from the previous enabled stage's result.")] = None,
    skip_stage: Annotated[Optional[List[int]], typer.Option(help="Leave this stage out (repeatable): the seed's training-stage ablation.")] = None,
    data: DataOpt = None,
    out: OutOpt = None,
    max_steps: MaxStepsOpt = None,
    base_model: BaseOpt = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar with the loss components.")] = True,
) -> None:
    """Train the stages in order (resuming a run folder where it stopped) and write the final checkpoint."""
    settings = _config(config, data, out, max_steps, base_model)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .data import DataError
    from .metrics import read_metrics, stage_summary
    from .model import ModelSetupError
    from .train import RunLayout, TrainingError, TrainingInterrupted, run_curriculum

    from planner.latent import ProjectionHeadError
    from planner.modeling import ModelLoadError

    try:
        final = run_curriculum(settings, only_stage=stage, skip_stages=skip_stage or (), progress=progress)
    except TrainingInterrupted as exc:
        _fail(str(exc), 130)
    except (DataError, ModelSetupError, ModelLoadError, ProjectionHeadError, TrainingError) as exc:
        _fail(str(exc))
    records = read_metrics(RunLayout(settings.out_dir).metrics_file)
    for s in settings.stages:
        summary = stage_summary(records, s.name)
        if summary is not None:
            typer.echo(json.dumps(summary))
    if final is not None:
        typer.echo(f"wrote {final} (serve it: python -m server --checkpoint {final})")
    else:
        typer.echo(f"stages left to train in {settings.out_dir}; the final checkpoint is written after the last one")


@app.command()
def targets(
    config: ConfigOpt,
    data: DataOpt = None,
    out: OutOpt = None,
    base_model: BaseOpt = None,
) -> None:
    """Encode the visual targets Z_gt of every stage's dataset into the cache (training does this too)."""
    settings = _config(config, data, out, None, base_model)
    from .data import DataError, load_examples
    from .model import ModelSetupError, load_trainee, resolve_base, resolve_device, resolve_dtype
    from .targets import build_visual_targets

    from planner.modeling import ModelLoadError

    device = resolve_device(settings.device)
    try:
        base = resolve_base(settings.base_model, settings.num_latent_tokens)
        trainee = load_trainee(settings, base, start_from=None, device=device, dtype=resolve_dtype(settings.dtype, device))
        paths = set()
        for s in settings.stages:
            if s.enabled and s.needs_visual_targets:
                examples = load_examples(settings.stage_data(s), prompt_style=settings.prompt_style,
                                         k=settings.num_latent_tokens)
                paths.update(p for e in examples for p in e.thought_images)
    except (DataError, ModelSetupError, ModelLoadError) as exc:
        _fail(str(exc))
    table = build_visual_targets(trainee.qwen, trainee.processor, sorted(paths), k=settings.num_latent_tokens,
                                 size=settings.visual_target_size, cache_dir=settings.cache_dir)
    typer.echo(json.dumps({"images": len(table), "cache": str(settings.cache_dir)}))


@app.command()
def evaluate(
    checkpoint: Annotated[Path, typer.Option(help="A planner checkpoint folder (planner.json).")],
    data: Annotated[List[Path], typer.Option(help="Dataset folder of held-out examples (repeatable).")],
    limit: Annotated[Optional[int], typer.Option(help="Examples to evaluate, spread evenly over the data.")] = None,
    mode: Annotated[str, typer.Option(help="Inference mode: adaptive, always or never.")] = "adaptive",
    max_new_tokens: Annotated[int, typer.Option(help="Generation budget per call, as the closed loop sends.")] = 1024,
    compile_decode: Annotated[bool, typer.Option(help="Compile the decode step (faster on CPU after ~15 s).")] = False,
    torch_threads: Annotated[Optional[int], typer.Option(help="CPU threads of torch.")] = None,
    per_example: Annotated[Optional[Path], typer.Option(help="Write one JSON row per example here.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Offline evaluation: the first action on held-out examples, executed in the simulator (one JSON object)."""
    from .data import DataError
    from .evaluate import evaluate as run_evaluation
    from .evaluate import load_dataset_examples, select

    from planner.manifest import ManifestError
    from planner.modeling import ModelLoadError
    from planner.registry import load_planner

    if mode not in ("adaptive", "always", "never"):
        _fail(f"--mode must be adaptive, always or never, got {mode!r}")
    _checked_reader_options(checkpoint, limit, torch_threads, model_only=False)
    try:
        examples = select(load_dataset_examples(data), limit)
        kwargs = {"compile_decode": compile_decode} if _is_model(checkpoint) else {}
        planner = load_planner(checkpoint, **kwargs)
    except (DataError, ManifestError, ModelLoadError) as exc:
        _fail(str(exc))
    planner.warmup()
    report = run_evaluation(planner, examples, checkpoint=str(checkpoint), data=[str(d) for d in data], mode=mode,
                            max_new_tokens=max_new_tokens, per_example=per_example, progress=progress)
    typer.echo(report.to_json())


@app.command()
def probe(
    checkpoint: Annotated[Path, typer.Option(help="A model checkpoint folder with a projection head f_phi.")],
    data: Annotated[List[Path], typer.Option(help="Dataset folder whose traces carry visual thoughts (repeatable).")],
    limit: Annotated[Optional[int], typer.Option(help="Examples to probe, spread evenly over the data.")] = None,
    pool: Annotated[int, typer.Option(help="Candidates per retrieval: its own Z_gt and pool - 1 others.")] = 32,
    torch_threads: Annotated[Optional[int], typer.Option(help="CPU threads of torch.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Alignment probe: f_phi(H) against its own Z_gt, the dataset-mean baseline and retrieval (one JSON object)."""
    from .data import DataError
    from .evaluate import load_dataset_examples, select
    from .probe import probe as run_probe

    from planner.manifest import ManifestError
    from planner.modeling import ModelLoadError
    from planner.registry import load_planner

    if pool < 2:
        _fail(f"--pool must be >= 2, got {pool}")
    _checked_reader_options(checkpoint, limit, torch_threads)
    try:
        examples = select(load_dataset_examples(data), limit)
        planner = load_planner(checkpoint)
        report = run_probe(planner, examples, checkpoint=str(checkpoint), pool=pool, progress=progress)
    except (DataError, ManifestError, ModelLoadError, ValueError, RuntimeError) as exc:
        _fail(str(exc))
    typer.echo(report.to_json())


@app.command()
def binding(
    checkpoint: Annotated[Path, typer.Option(help="A model checkpoint folder.")],
    data: Annotated[List[Path], typer.Option(help="Dataset folder of mid-episode examples (repeatable).")],
    limit: Annotated[Optional[int], typer.Option(help="Examples with an object held, spread evenly over the data.")] = None,
    torch_threads: Annotated[Optional[int], typer.Option(help="CPU threads of torch.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Binding probe: teacher-forced, does the checkpoint name the held object among the scene's (one JSON object)."""
    from .binding import binding as run_binding
    from .binding import held_object

    _held_object_probe(run_binding, held_object, checkpoint, data, limit, torch_threads, progress)


@app.command()
def placing(
    checkpoint: Annotated[Path, typer.Option(help="A model checkpoint folder.")],
    data: Annotated[List[Path], typer.Option(help="Dataset folder of mid-episode examples (repeatable).")],
    limit: Annotated[Optional[int], typer.Option(help="Examples with an object held, spread evenly over the data.")] = None,
    torch_threads: Annotated[Optional[int], typer.Option(help="CPU threads of torch.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Place probe: teacher-forced, the digits of the held object's place point against the reference and against
    copying the target's listed point (one JSON object)."""
    from .binding import held_object
    from .placing import placing as run_placing

    _held_object_probe(run_placing, held_object, checkpoint, data, limit, torch_threads, progress)


@app.command()
def seeing(
    checkpoint: Annotated[Path, typer.Option(help="A model checkpoint folder (a base, or a planner on one).")],
    data: Annotated[List[Path], typer.Option(help="A `datagen perception` folder of held-out renders (repeatable).")],
    limit: Annotated[Optional[int], typer.Option(help="Examples to read, spread evenly over the data.")] = None,
    torch_threads: Annotated[Optional[int], typer.Option(help="CPU threads of torch.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Seeing probe: teacher-forced, the digits of each movable object's point in a scene description, against a
    blind guess of their mean (one JSON object)."""
    from .data import DataError
    from .evaluate import load_dataset_examples, select
    from .seeing import seeing as run_seeing

    from planner.manifest import ManifestError
    from planner.modeling import ModelLoadError
    from planner.registry import load_planner

    _checked_reader_options(checkpoint, limit, torch_threads)
    try:
        examples = select([e for e in load_dataset_examples(data) if e.is_perception], limit)
        if not examples:  # before the model loads
            raise DataError(f"{', '.join(map(str, data))}: no perception example; give a `datagen perception` folder")
        planner = load_planner(checkpoint)
        report = run_seeing(planner, examples, checkpoint=str(checkpoint), progress=progress)
    except (DataError, ManifestError, ModelLoadError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(report.to_json())


def _held_object_probe(run, held_object, checkpoint: Path, data: List[Path], limit: Optional[int],
                       torch_threads: Optional[int], progress: bool) -> None:
    """A teacher-forced probe over the examples whose facts hold an object; exit 2 with the reason on bad input."""
    from .data import DataError
    from .evaluate import load_dataset_examples, select

    from planner.manifest import ManifestError
    from planner.modeling import ModelLoadError
    from planner.registry import load_planner

    _checked_reader_options(checkpoint, limit, torch_threads)
    try:
        held = [e for e in load_dataset_examples(data) if held_object(e.record.constraints) is not None]
        planner = load_planner(checkpoint)
        report = run(planner, select(held, limit), checkpoint=str(checkpoint), progress=progress)
    except (DataError, ManifestError, ModelLoadError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(report.to_json())


def _checked_reader_options(checkpoint: Path, limit: Optional[int], torch_threads: Optional[int], *,
                            model_only: bool = True) -> None:
    """The options the commands that read a checkpoint over examples share: exit 2 on a bad one, else apply them."""
    if limit is not None and limit < 1:
        _fail(f"--limit must be >= 1, got {limit}")
    if model_only and not _is_model(checkpoint):
        _fail(f"{checkpoint}: not a model checkpoint (planner.json with kind 'model')")
    if torch_threads is not None:
        import torch

        torch.set_num_threads(torch_threads)


def _is_model(checkpoint: Path) -> bool:
    from planner.manifest import Manifest, ManifestError

    try:
        return Manifest.load(checkpoint).kind == "model"
    except ManifestError:
        return False


def main(argv: Optional[Sequence[str]] = None) -> None:
    app(args=None if argv is None else list(argv), prog_name="python -m training")
