"""Trace expansion by a language model behind any OpenAI-compatible chat endpoint, with the seed's expansion prompt
(appendix D.1, verbatim). The reply must be JSON with one entry per step and matching indices; anything else, and any
transport error, falls back to the deterministic expander for that example, and the fallback is counted.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from planner.grammar import PromptStyle
from apivot_client.task_language import Goal, category

from .expand import StepView, TemplateExpander

EXPANSION_PROMPT = """You are given structured planning steps from a robot task-planning trace. Your job is to convert each step into natural reasoning that explains how a planner would think about the decision.

For EACH step, write 2-3 sentences of reasoning that follow this structure:
   1. State what the action does in the context of the task.
   2. Identify the key constraint that matters at this step.
   3. Explain why the selected modality (text or text_image_post) is appropriate.

At the end, indicating that the task is complete and that it will output the final answer. Do NOT add this earlier. The reasoning should sound like a planner thinking through the decision, not like metadata description.

Reasoning style requirements:
   - Write in natural reasoning style.
   - Write reasoning in first-person planner voice (e.g. 'I need to...').
   - Do not simply restate the reason string. Expand it into natural reasoning.
   - Keep reasoning aligned to each step.
   - Be concise but explanatory.

Output format:
Return the reasoning as JSON.
[{"step_index": 0, "reasoning": "reasoning paragraph"},
   ...
   {"step_index": n, "reasoning": "reasoning paragraph + closing sentence"}]

Requirements:
   - Output ONLY valid JSON.
   - Do not include explanations outside JSON.
   - Do not include markdown.
   - Do not include commentary.
   - One entry per step.
   - Step indices must match input.
   - For the FINAL step only, append one additional closing sentence.

Example Input:
Step 0:
Action: Move carrot into fridge
Action purpose: place a goal object into the target container
Constraint type: future_geometric_feasibility
Modality: Text_image_post
Why this modality: placement must preserve space for remaining objects

Example Output:
{"step_index": 0, "reasoning": "I move the carrot into the fridge to place one of the goal objects into the target container. The key constraint is preserving enough room for the other vegetables. A post-action image is useful because I need to check whether the exact placement leaves space for future objects."}

--------------------------------

Reminder of your goal: For each step, you are expanding a structured planning decision into natural reasoning that reflects how a task planner would think. For the FINAL STEP ONLY, append an additional closing sentence. The closing sentence must clearly indicate that the task is complete and that it will output the final answer. Do NOT add this to any earlier steps.
Your reasoning should:
   - clearly connect the action to the task goal
   - explain the key constraint affecting the decision
   - justify why text or visual inspection is needed
   - sound like deliberate decision-making, not data description

Do not copy the template wording, list fields, repeat the reason string verbatim, invent new motivations, or add unnecessary verbosity. Focus on producing clear, natural, step-by-step planner reasoning that could realistically guide execution of the task.

Now generate reasoning for the following steps.

{INSERT STEPS FOR A GIVEN TRACE}"""

# Reasoning that would change how the trace parses (step marks, section tags, visual-thought or image tokens, an
# "Answer:" line) is rejected rather than repaired.
_FORBIDDEN = re.compile(
    r"step\s+\d+\s*:|</?think>|</?answer>|<\|vt_|<\|image_|<image_|(^|\n)\s*answer\s*:", re.IGNORECASE
)
MAX_REASONING_CHARS = 2000


class ExpansionRejected(ValueError):
    """A model reply that is not the JSON the prompt asks for: ``kind`` is countable, the message names the problem."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class LLMExpanderConfig:
    base_url: str
    model: str
    api_key_env: str = "APIVOT_EXPANDER_API_KEY"
    temperature: float = 0.2
    timeout_s: float = 60.0
    max_retries: int = 1
    concurrency: int = 4


def describe_step(index: int, step: StepView, goal: Goal) -> str:
    """One step of the prompt's input, in the fields of the seed's example."""
    s = step.subgoal
    if s.kind == "open":
        action = f"Open {s.object}"
        purpose = f"satisfy a precondition: open {s.object} so objects can be placed inside"
    elif s.placement == "obstacle_clearing":
        action = f"Move {s.object} out of {s.source} onto {s.target}"
        purpose = f"clear an obstacle to free space in {s.source}"
    elif s.placement == "repositioning":
        action = f"Move {s.object} from {s.source} to {s.target}"
        purpose = "move an object out of the way of later placements"
    else:
        action = f"{'Place the held' if step.held else 'Move'} {s.object} into {s.target}"
        if goal.family != "containment" and s.object not in goal.containers:
            purpose = f"sort a {category(s.object)} into the container for its food type"
        else:
            purpose = "place a goal object into the target container"
    return "\n".join(
        [
            f"Step {index}:",
            f"Action: {action}",
            f"Action purpose: {purpose}",
            f"Constraint type: {s.constraint_type}",
            f"Modality: {'Text_image_post' if step.visual_thought else 'Text'}",
            f"Why this modality: {_why(step)}",
        ]
    )


def _why(step: StepView) -> str:
    s = step.subgoal
    if s.constraint_type == "symbolic_precondition":
        return "the opened interior grounds the placements that follow" if step.visual_thought else (
            "symbolic precondition, no placement to verify"
        )
    if not step.visual_thought:
        return "ample free space, the fit is not in doubt" if s.constraint_type == "unconstrained" else (
            "the fit can be judged from the current view"
        )
    if s.constraint_type == "unconstrained":
        return "keep track of the layout as it fills up"
    if s.constraint_type == "current_geometric":
        return f"object is large relative to the free space left in {s.target}"
    if s.placement == "obstacle_clearing":
        return "clearing must free enough space for the remaining goal objects"
    return "placement must preserve space for remaining objects"


def build_prompt(goal: Goal, steps: Sequence[StepView]) -> str:
    body = f"Task goal: {goal.sentence()}\n\n" + "\n\n".join(describe_step(i, s, goal) for i, s in enumerate(steps))
    return EXPANSION_PROMPT.replace("{INSERT STEPS FOR A GIVEN TRACE}", body)


def validate_reply(content: str, n_steps: int) -> list[str]:
    """The reasoning texts of a model reply, or ExpansionRejected naming the first problem."""
    text = content.strip()
    fence = re.fullmatch(r"```(?:json)?\s*(.*?)\s*```", text, re.DOTALL)
    if fence:
        text = fence.group(1)
    try:
        entries = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ExpansionRejected("invalid_json", f"not valid JSON: {exc.msg}") from exc
    if not isinstance(entries, list):
        raise ExpansionRejected("not_a_list", "not a JSON list")
    if len(entries) != n_steps:
        raise ExpansionRejected("wrong_step_count", f"{len(entries)} entries for {n_steps} steps")
    texts = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or set(entry) != {"step_index", "reasoning"}:
            raise ExpansionRejected("bad_entry", f"entry {i} is not {{step_index, reasoning}}")
        if type(entry["step_index"]) is not int or entry["step_index"] != i:
            raise ExpansionRejected("wrong_step_index", f"entry {i} has step_index {entry['step_index']!r}")
        reasoning = entry["reasoning"]
        if not isinstance(reasoning, str) or not reasoning.strip():
            raise ExpansionRejected("empty_reasoning", f"entry {i} has no reasoning text")
        if len(reasoning) > MAX_REASONING_CHARS:
            raise ExpansionRejected("too_long", f"entry {i} reasoning is longer than {MAX_REASONING_CHARS} characters")
        if _FORBIDDEN.search(reasoning):
            raise ExpansionRejected("trace_markup", f"entry {i} reasoning contains trace markup")
        texts.append(" ".join(reasoning.split()))
    return texts


class LLMExpander:
    """Expands through a chat endpoint; falls back to ``fallback`` per example on any failure.

    Successful replies are cached in ``cache_path`` (JSONL keyed by a hash of model, example id and prompt), so an
    interrupted expansion resumes without paying for the same calls again. The example id is part of the key so that
    two examples with the same skeleton still get their own wording."""

    def __init__(self, config: LLMExpanderConfig, fallback: TemplateExpander, cache_path: Optional[Path] = None):
        from openai import OpenAI

        api_key = os.environ.get(config.api_key_env)
        if not api_key:
            raise ValueError(f"the LLM expander needs an API key in the environment variable {config.api_key_env}")
        self.config = config
        self.fallback = fallback
        self.client = OpenAI(
            base_url=config.base_url, api_key=api_key, timeout=config.timeout_s, max_retries=config.max_retries
        )
        self.calls = 0
        self.fallbacks = 0
        self.fallback_reasons: Counter[str] = Counter()
        self.cache_hits = 0
        self._lock = threading.Lock()
        self._cache_path = cache_path
        self._cache: dict[str, list[str]] = _load_cache(cache_path) if cache_path else {}

    def expand(self, example_id: str, goal: Goal, steps: Sequence[StepView], style: PromptStyle) -> list[str]:
        prompt = build_prompt(goal, steps)
        key = hashlib.sha256(f"{self.config.model}\n{example_id}\n{prompt}".encode()).hexdigest()
        with self._lock:
            if key in self._cache:
                self.cache_hits += 1
                return list(self._cache[key])
            self.calls += 1
        try:
            reply = self.client.chat.completions.create(
                model=self.config.model,
                messages=[{"role": "user", "content": prompt}],
                temperature=self.config.temperature,
            )
            texts = validate_reply(reply.choices[0].message.content or "", len(steps))
        except Exception as exc:  # any failure of an external service falls back; the reason is counted
            with self._lock:
                self.fallbacks += 1
                self.fallback_reasons[_reason(exc)] += 1
            return self.fallback.expand(example_id, goal, steps, style)
        with self._lock:
            self._cache[key] = texts
            if self._cache_path is not None:
                with self._cache_path.open("a") as f:
                    f.write(json.dumps({"key": key, "texts": texts}) + "\n")
        return texts

    def expand_all(self, jobs: Sequence[tuple[str, Goal, Sequence[StepView], PromptStyle]]) -> list[list[str]]:
        with ThreadPoolExecutor(max_workers=max(1, self.config.concurrency)) as pool:
            return list(pool.map(lambda job: self.expand(*job), jobs))

    def report(self) -> dict:
        return {
            "kind": "llm",
            "model": self.config.model,
            "base_url": self.config.base_url,
            "calls": self.calls,
            "cache_hits": self.cache_hits,
            "fallbacks": self.fallbacks,
            "fallback_reasons": dict(sorted(self.fallback_reasons.items())),
        }


def _reason(exc: Exception) -> str:
    return exc.kind if isinstance(exc, ExpansionRejected) else type(exc).__name__


def _load_cache(path: Path) -> dict[str, list[str]]:
    cache: dict[str, list[str]] = {}
    if not path.is_file():
        return cache
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
            cache[entry["key"]] = list(entry["texts"])
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut short by an interruption; that call is simply made again
    return cache
