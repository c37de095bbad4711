"""Load any planner from a checkpoint folder, by the manifest's ``kind``.

Imports are lazy so that non-model planners (and the harness) never pay for importing torch.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Optional

from .interface import Planner
from .manifest import Manifest

PLANNER_KINDS: dict[str, str] = {
    "model": "planner.runtime:ModelPlanner",
    "fast_downward": "planner.baselines.fast_downward:FastDownwardPlanner",
    "random": "planner.baselines.random_planner:RandomPlanner",
}


def load_planner(
    checkpoint_dir: str | Path, name: Optional[str] = None, *, manifest: Optional[Manifest] = None, **kwargs
) -> Planner:
    """Build the planner a checkpoint folder describes; ``name`` overrides the manifest's name. ``manifest``: the
    folder's manifest when the caller has already read it; ``kwargs`` go to the kind's ``from_checkpoint``."""
    manifest = manifest or Manifest.load(checkpoint_dir)
    module_name, _, class_name = PLANNER_KINDS[manifest.kind].partition(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls.from_checkpoint(Path(checkpoint_dir), manifest, name=name or manifest.name, **kwargs)
