"""A general-purpose VLM behind any OpenAI-compatible chat-completions API (seed appendix C.2), as a harness planner.

Hosted models (Gemini's and OpenAI's compatible endpoints) or a vLLM-served Qwen3-VL-8B-Thinking are prompted
exactly as the seed prompts its VLM baselines: the text-only planning prompt (``planner.prompts``, style ``text``)
filled from the observation, and the image. The ``Answer:`` section is parsed by the same grammar as every model
planner's. Token usage is the API's: completion tokens, with the internal reasoning tokens of extended-thinking
models (``usage.completion_tokens_details.reasoning_tokens``) counted as reasoning when the API reports them.

Configuration (``python -m sim_harness eval --harness-planner remote_vlm``):
- ``--endpoint`` the API's base URL (``https://api.openai.com/v1``, ``http://127.0.0.1:8000/v1`` for vLLM or for
  this project's own server, whose ``/v1/chat/completions`` serves every hosted planner);
- ``--planner`` the model name (required);
- the key: ``--api-key``, else the environment variable named by ``--option api_key_env=NAME`` (default
  ``OPENAI_API_KEY``); the key itself is never written to the run folder;
- ``--temperature`` (default 0) and ``--max-new-tokens`` (sent as ``max_completion_tokens``);
- ``--option thinking_budget=N``: a cap on reasoning tokens, sent as the body field named by
  ``--option thinking_budget_field=NAME`` (default ``max_reasoning_tokens``, this server's; ``thinking_token_budget``
  for recent vLLM);
- ``--option extra_body=JSON``: provider-specific fields merged into the body (e.g.
  ``{"chat_template_kwargs": {"enable_thinking": true}}`` or ``{"reasoning_effort": "high"}``);
- ``--option seed=false``: do not send the per-call seed (for APIs that reject it).
"""

from __future__ import annotations

import json
import os
import time
from typing import Any, Optional

from apivot_client import encode_image
from apivot_client.models import CheckpointIdentity, InvalidAction, PlanResponse, Timing, Usage
from planner.grammar import parse_output
from planner.prompts import build_prompt

from sim_harness.evaluation.planners import (
    Episode,
    EpisodePlanner,
    Outage,
    PlannerConfig,
    PlannerConfigError,
    PlannerReply,
    register_planner,
)

OPTIONS = ("api_key_env", "thinking_budget", "thinking_budget_field", "extra_body", "seed")
PROMPT_STYLE = "text"


def _options(config: PlannerConfig) -> dict[str, Any]:
    options = dict(config.options)
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise PlannerConfigError(f"remote_vlm: unknown option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    body: dict[str, Any] = {}
    if "extra_body" in options:
        try:
            body = json.loads(options["extra_body"])
        except json.JSONDecodeError as exc:
            raise PlannerConfigError(f"remote_vlm: extra_body is not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise PlannerConfigError("remote_vlm: extra_body must be a JSON object")
    if "thinking_budget" in options:
        budget = options["thinking_budget"]
        if not budget.isdigit() or int(budget) < 1:
            raise PlannerConfigError(f"remote_vlm: thinking_budget must be a positive integer, got {budget!r}")
        body[options.get("thinking_budget_field", "max_reasoning_tokens")] = int(budget)
    seed = options.get("seed", "true").lower()
    if seed not in ("true", "false"):
        raise PlannerConfigError(f"remote_vlm: seed must be true or false, got {options['seed']!r}")
    return {"api_key_env": options.get("api_key_env", "OPENAI_API_KEY"), "extra_body": body, "seed": seed == "true"}


@register_planner("remote_vlm")
class RemoteVlmPlanner(EpisodePlanner):
    """The seed's text-only prompt and the image to an OpenAI-compatible chat API; the answer parsed by the grammar.

    Server errors (5xx, 429, connection failures, timeouts) are retried with exponential backoff and counted; once
    the API has been failing for the endpoint timeout the run stops (resumable). Any other API error is this
    call's failed step.
    """

    def __init__(self, config: PlannerConfig) -> None:
        import openai

        if not config.endpoint or not config.planner:
            raise PlannerConfigError("remote_vlm needs --endpoint (the API's base URL) and --planner (the model name)")
        if len(config.endpoints) > 1:
            raise PlannerConfigError("remote_vlm takes one --endpoint (a hosted API balances its own load)")
        settings = _options(config)
        api_key = config.api_key or os.environ.get(settings["api_key_env"])
        if not api_key:
            raise PlannerConfigError(f"remote_vlm: no API key: pass --api-key or set ${settings['api_key_env']}")
        self.config = config
        self.model = config.planner
        self._extra_body = settings["extra_body"]
        self._send_seed = settings["seed"]
        self._outage = Outage(config.endpoint, config.endpoint_timeout_s, config.backoff_s)
        self._openai = openai
        self._client = openai.OpenAI(
            base_url=config.endpoint, api_key=api_key, timeout=config.request_timeout_s, max_retries=0
        )
        try:
            self._client.models.list()
        except (openai.APIConnectionError, openai.AuthenticationError, openai.PermissionDeniedError) as exc:
            self._client.close()
            raise PlannerConfigError(f"{config.endpoint} is not a usable chat-completions API: {exc}") from None
        except openai.APIError:
            pass  # some compatible APIs list no models; the first call will tell

    @classmethod
    def from_config(cls, config: PlannerConfig) -> "RemoteVlmPlanner":
        return cls(config)

    def describe(self) -> dict[str, Any]:
        return {"api": self.config.endpoint, "model": self.model, "prompt_style": PROMPT_STYLE,
                "extra_body": self._extra_body}

    def label(self) -> str:
        return self.model

    def identity(self) -> dict[str, Any]:
        return {"kind": self.kind, "model": self.model}

    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        request_id = episode.request_id(step)
        prompt = build_prompt(PROMPT_STYLE, goal=observation.goal, objects=observation.objects,
                              constraints=observation.constraints, n_arms=observation.n_arms)
        image_url = "data:image/png;base64," + encode_image(observation.rgb)
        messages = [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": image_url}},
            {"type": "text", "text": prompt},
        ]}]
        options: dict[str, Any] = {"temperature": self.config.temperature,
                                   "max_completion_tokens": self.config.max_new_tokens}
        if self._send_seed:
            options["seed"] = episode.call_seed(step)
        if self._extra_body:
            options["extra_body"] = self._extra_body
        server_errors = 0
        while True:
            started = time.perf_counter()
            try:
                completion = self._client.chat.completions.create(model=self.model, messages=messages, **options)
                self._outage.answered()
                break
            except (self._openai.APIConnectionError, self._openai.RateLimitError, self._openai.InternalServerError) as exc:
                time.sleep(self._outage.failed(exc))
                server_errors += 1
            except self._openai.APIStatusError as exc:
                self._outage.answered()
                return PlannerReply(response=None, request_id=request_id, server_errors=server_errors,
                                    error=f"API error {exc.status_code}: {exc.message}")
        elapsed_ms = (time.perf_counter() - started) * 1000.0
        return PlannerReply(response=self._response(completion, observation, elapsed_ms), request_id=request_id,
                            server_errors=server_errors)

    def _response(self, completion, observation: Any, elapsed_ms: float) -> PlanResponse:
        choice = completion.choices[0] if completion.choices else None
        message = choice.message if choice is not None else None
        content = getattr(message, "content", None) or ""
        parsed = parse_output(content, [o.name for o in observation.objects], style=PROMPT_STYLE)
        if choice is None:
            parsed.invalid_actions = [InvalidAction(line="", reason="the API returned no choice")]
        # Thinking models served by vLLM return their internal reasoning beside the content.
        thinking = getattr(message, "reasoning_content", None) or getattr(message, "reasoning", None)
        return PlanResponse(
            id=completion.id or f"remote-{time.time_ns()}",
            planner=self.model,
            checkpoint=CheckpointIdentity(name=completion.model or self.model,
                                          hash=completion.system_fingerprint or "remote"),
            mode="never",
            trace=f"<think>{thinking}</think>{content}" if isinstance(thinking, str) and thinking else content,
            steps=parsed.steps,
            actions=parsed.actions,
            invalid_actions=parsed.invalid_actions,
            finish_reason="length" if choice is not None and choice.finish_reason == "length" else "stop",
            usage=api_usage(completion.usage),
            timing=Timing(decode_ms=elapsed_ms, total_ms=elapsed_ms),
        )


def api_usage(usage) -> Usage:
    """The contract's Usage from an OpenAI usage object: reasoning tokens from completion_tokens_details when the
    API reports them (extended thinking), the rest of the completion counted as the answer."""
    if usage is None:
        return Usage()
    completion = usage.completion_tokens or 0
    details = getattr(usage, "completion_tokens_details", None)
    reasoning = min(completion, (getattr(details, "reasoning_tokens", None) or 0) if details is not None else 0)
    return Usage(prompt_tokens=usage.prompt_tokens or 0, reasoning_tokens=reasoning,
                 answer_tokens=completion - reasoning, completion_tokens=completion)
