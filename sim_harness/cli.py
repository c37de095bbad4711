"""The ``python -m sim_harness`` command line: one typer app that the harness's modules register commands on.

``render`` lives here. Other commands (``eval``, ``expert``, ``report``, ``datagen``) are defined in their own
modules with ``@app.command()`` on this ``app``; ``main`` imports those modules, when present, before running.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="PyBullet kitchen task suite for APIVOT planners.")

# Modules that add their commands to ``app`` when imported (``app.command()`` or ``app.add_typer``).
COMMAND_MODULES = ("sim_harness.evaluation.cli", "sim_harness.report", "sim_harness.datagen.cli")


@app.callback()
def _root() -> None:
    """PyBullet kitchen task suite: render instances, run the expert and planners, build datasets."""


@app.command()
def render(
    suite: str = typer.Option(..., help="Suite name, e.g. containment/id."),
    index: int = typer.Option(..., min=0, help="Instance index within the suite."),
    seed: int = typer.Option(0, min=0, help="Suite seed."),
    out: Path = typer.Option(..., help="PNG to write."),
    size: int = typer.Option(448, min=64, max=2048, help="Rendered image size (square)."),
    scale: int = typer.Option(2, min=1, max=4, help="Upscale factor of the labelled picture, for legibility."),
    steps: int = typer.Option(0, min=0, help="Execute this many actions of the expert's plan first."),
) -> None:
    """Render an instance's observation with the object labels drawn, for a person to look at."""
    from .env import KitchenEnv
    from .suites import SuiteError, make_instance
    from .visualize import labelled

    try:
        instance = make_instance(suite, index, seed)
    except SuiteError as exc:
        raise typer.BadParameter(str(exc)) from exc
    with KitchenEnv(instance, image_size=size) as env:
        for action in instance.reference_plan[:steps]:
            env.step(action)
        obs = env.observe()
    picture = labelled(obs, scale=scale)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    picture.save(tmp, format="PNG")
    os.replace(tmp, out)
    typer.echo(f"{out}: {instance.goal.sentence()}")
    for line in obs.constraints:
        typer.echo(f"  {line}")


def load_commands() -> None:
    """Import the command modules that exist; one that fails to import is named on stderr, not fatal to the rest."""
    for module in COMMAND_MODULES:
        try:
            if importlib.util.find_spec(module) is not None:
                importlib.import_module(module)
        except Exception as exc:  # a broken sibling module must not take `render` down with it
            typer.echo(f"warning: commands of {module} unavailable: {type(exc).__name__}: {exc}", err=True)


def main(argv: Optional[list[str]] = None) -> None:
    load_commands()
    app(args=argv)
