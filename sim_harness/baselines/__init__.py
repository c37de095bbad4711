"""Harness-side baselines (seed §4.1, appendix C): planners that run inside the evaluator, beside ``endpoint``.

- ``vlm_tamp``: VLM-TAMP-style — subgoals from any /plan endpoint, refined by the expert's placement search.
- ``remote_vlm``: a general-purpose VLM behind any OpenAI-compatible chat-completions API, prompted with the seed's
  text-only prompt.
- ``reflect_vlm``: Reflect-VLM-style — any /plan endpoint proposes, the simulator imagines the first n actions'
  outcome, and the endpoint is asked again with that outcome.

Importing this package registers them with ``sim_harness.evaluation.planners`` (it is one of ``PLANNER_MODULES``).
Server-hosted baselines (Fast Downward, random, text-prompt checkpoints) live in ``planner/`` and run through
``endpoint``. See docs/baselines.md.
"""

from . import reflect_vlm, remote_vlm, vlm_tamp

__all__ = ["reflect_vlm", "remote_vlm", "vlm_tamp"]
