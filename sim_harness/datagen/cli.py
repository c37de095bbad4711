"""``python -m sim_harness datagen``: generate a reference-trace dataset, or write another modality variant of one.

    python -m sim_harness datagen --suite containment/train --n 2000 --seed 0 --workers 2 --out data/contain
    python -m sim_harness datagen variant --src data/contain --modality adaptive --share 0.5 --out data/contain-50
    python -m sim_harness datagen perception --src data/contain --out data/contain-perception
    python -m sim_harness datagen relabel --run runs/eval/contain --out data/contain-relabelled
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .dataset import DatasetError, VariantConfig, read_settings, write_variant
from .llm_expand import LLMExpanderConfig
from .modality import STRATEGIES, ModalityPolicy

app = typer.Typer(
    help="Reference-trace datasets: expert demonstrations annotated, expanded into traces, with future images.",
    invoke_without_command=True,
    add_completion=False,
)

def _summary(stats: dict) -> str:
    keys = ("n_examples", "n_demonstrations", "visual_thought_share", "modality", "skipped_instances")
    return json.dumps({k: stats[k] for k in keys if k in stats})


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@app.callback()
def datagen(
    ctx: typer.Context,
    suite: Annotated[Optional[str], typer.Option(help="Suite split, e.g. containment/train.")] = None,
    n: Annotated[int, typer.Option(help="Examples to generate.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the suite's instances and of the trace wording.")] = 0,
    workers: Annotated[int, typer.Option(help="Simulation processes.")] = 2,
    out: Annotated[Optional[Path], typer.Option(help="Dataset folder (resumed when it exists).")] = None,
    image_size: Annotated[int, typer.Option(help="Square image side in pixels.")] = 448,
    mid_episode: Annotated[bool, typer.Option(help="Also make examples from every intermediate state.")] = True,
    widen: Annotated[bool, typer.Option(help="Move each reference place point to where it has room to spare.")] = True,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Generate a dataset folder from a suite's expert demonstrations (resumable, deterministic by seed), with its
    adaptive variant (share 0.75, K = 16); write other variants with the `variant` command."""
    if ctx.invoked_subcommand is not None:
        return
    from .generate import GenerationConfig, generate

    if suite is None or out is None:
        _fail("datagen needs --suite and --out (or a subcommand: variant)")
    try:
        config = GenerationConfig(suite=suite, n=n, seed=seed, workers=workers, image_size=image_size,
                                  mid_episode=mid_episode, widen=widen)
        stats = generate(config, out, progress=progress)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(_summary(stats))


# Which modality each of variant's modality options steers; given with another, it would be silently ignored.
_MODALITY_OF_OPTION = {"--share": "adaptive", "--threshold": "adaptive", "--p": "random", "--seed": "random"}


def _refuse_options_of_other_modalities(modality: str, given: dict[str, Optional[float]]) -> None:
    misplaced = [option for option, value in given.items() if value is not None and _MODALITY_OF_OPTION[option] != modality]
    if misplaced:
        raise ValueError(", ".join(f"{option} applies to --modality {_MODALITY_OF_OPTION[option]}" for option in misplaced)
                         + f", not {modality} (it would be ignored)")


@app.command()
def variant(
    src: Annotated[Path, typer.Option(help="A generated dataset folder.")],
    out: Annotated[Path, typer.Option(help="Where to write the variant (may be --src itself).")],
    n: Annotated[Optional[int], typer.Option(help="Examples (default: the source's n).")] = None,
    modality: Annotated[str, typer.Option(help=f"Which steps get a visual thought: {', '.join(STRATEGIES)}.")] = "adaptive",
    share: Annotated[
        Optional[float], typer.Option(help="adaptive: target share of steps with a visual thought (default 0.75).")
    ] = None,
    threshold: Annotated[
        Optional[float], typer.Option(help="adaptive: a fixed tightness threshold instead of searching one for --share.")
    ] = None,
    p: Annotated[
        Optional[float], typer.Option("--p", help="random: probability that a step gets a visual thought (default 0.75).")
    ] = None,
    seed: Annotated[Optional[int], typer.Option(help="random: seed of the draws (default: the source's seed).")] = None,
    k: Annotated[int, typer.Option("--k", help="Pad tokens per visual thought (the checkpoint's num_latent_tokens).")] = 16,
    expander: Annotated[str, typer.Option(help="deterministic, or llm (an OpenAI-compatible chat endpoint).")] = "deterministic",
    llm_base_url: Annotated[Optional[str], typer.Option(help="llm: base URL, e.g. http://127.0.0.1:8000/v1.")] = None,
    llm_model: Annotated[Optional[str], typer.Option(help="llm: model name.")] = None,
    llm_key_env: Annotated[str, typer.Option(help="llm: environment variable holding the API key.")] = "APIVOT_EXPANDER_API_KEY",
    llm_concurrency: Annotated[int, typer.Option(help="llm: requests in flight.")] = 4,
    tokenizer: Annotated[
        Optional[Path], typer.Option(help="Folder with a tokenizer.json for token counts (default: checkpoints/tiny-random).")
    ] = None,
    restate_points: Annotated[
        bool, typer.Option(help="End each step's text with its target's listed point, as the object list writes it.")
    ] = False,
    restate_occupants: Annotated[
        bool, typer.Option(help="With --restate-points: go on with what the facts put in or on the target, and where.")
    ] = False,
) -> None:
    """Write another modality variant of a generated dataset without simulating again (images are linked)."""
    try:
        if expander not in ("deterministic", "llm"):
            raise ValueError(f"unknown expander {expander!r}; known: deterministic, llm")
        llm = None
        if expander == "llm":
            if not llm_base_url or not llm_model:
                raise ValueError("--expander llm needs --llm-base-url and --llm-model")
            llm = LLMExpanderConfig(base_url=llm_base_url, model=llm_model, api_key_env=llm_key_env,
                                    concurrency=llm_concurrency)
        _refuse_options_of_other_modalities(modality, {"--share": share, "--threshold": threshold, "--p": p,
                                                       "--seed": seed})
        draws_seed = read_settings(src)["seed"] if seed is None else seed
        chosen = {key: value for key, value in (("share", share), ("p", p)) if value is not None}
        policy = ModalityPolicy(strategy=modality, threshold=threshold, seed=draws_seed, **chosen)  # type: ignore[arg-type]
        config = VariantConfig(modality=policy, k=k, expander=expander, llm=llm, tokenizer=tokenizer,  # type: ignore[arg-type]
                               restate_points=restate_points, restate_occupants=restate_occupants)
        stats = write_variant(src, out, config, n=n)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(_summary(stats))


@app.command()
def perception(
    src: Annotated[Path, typer.Option(help="A generated dataset folder.")],
    out: Annotated[Path, typer.Option(help="Where to write the perception examples.")],
    n: Annotated[Optional[int], typer.Option(help="Examples (default: one per rendered state of every demonstration).")] = None,
    order: Annotated[str, typer.Option(help="Order of the point lines: scene (the scene's), or left-to-right (each "
                                            "kind's objects by x, which the image shows).")] = "scene",
) -> None:
    """Write scene-description examples (object points, contents, where a held object fits) from a dataset's
    rendered states, for pretraining a base that sees; no simulation, images are linked."""
    from .perception import write_perception

    try:
        stats = write_perception(src, out, n=n, order=order)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(json.dumps(stats))


@app.command()
def relabel(
    run: Annotated[Path, typer.Option(help="An evaluation run folder (python -m sim_harness eval --out).")],
    out: Annotated[Path, typer.Option(help="Dataset folder to write (resumed when it exists).")],
    source: Annotated[
        Optional[Path],
        typer.Option(help="The dataset the planner trained on: states its demonstrations show are left out."),
    ] = None,
    episodes: Annotated[Optional[int], typer.Option(help="Only the episodes of instance indices 0..N-1.")] = None,
    workers: Annotated[int, typer.Option(help="Simulation processes.")] = 2,
    image_size: Annotated[int, typer.Option(help="Square image side in pixels (the source dataset's).")] = 448,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Every state the run's planner reached, labelled by the expert from there (DAgger), as a dataset folder with
    its adaptive variant; write other variants of it with the `variant` command."""
    from .relabel import relabel as relabel_run

    try:
        stats = relabel_run(run, out, source=source, episodes=episodes, workers=workers, image_size=image_size,
                            progress=progress)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(_summary(stats))
