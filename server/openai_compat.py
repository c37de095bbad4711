"""An OpenAI-compatible face on the same planners: ``POST /v1/chat/completions`` and ``GET /v1/models``.

The official ``openai`` client works against it, so a remote-VLM planner can be tested against a real peer. A chat
call carries the seed's planning prompt (either style, as ``planner.prompts.build_prompt`` fills it) and one image
as a ``data:`` URL; the prompt is read back into the contract's fields by inverting the same templates, so the two
directions cannot drift. The call then takes exactly the /plan path, and the planner's trace is the message content.
"""

from __future__ import annotations

import functools
import time
from typing import Literal, Optional, Union

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from apivot_client.models import Mode, PlanRequest, PlanResponse, StrictBool, StrictFloat, StrictInt
from planner.prompts import PromptParseError, parse_prompt

from .errors import ApiError, error_responses, require_json, validation_error
from .guard import disconnected, request_state
from .streaming import chat_chunks, open_plan_stream

router = APIRouter(prefix="/v1", tags=["openai"])


# -- wire models (the subset of OpenAI's chat schema a planner needs; other OpenAI fields are ignored) -----------


class _Lenient(BaseModel):
    model_config = ConfigDict(extra="ignore")


class ImageURL(_Lenient):
    url: str


class ContentPart(_Lenient):
    type: str
    text: Optional[str] = None
    image_url: Optional[ImageURL] = None


class ChatMessage(_Lenient):
    role: str
    content: Union[str, list[ContentPart], None] = None


class StreamOptions(_Lenient):
    include_usage: StrictBool = False


class ChatCompletionRequest(_Lenient):
    model: str = Field(..., min_length=1, max_length=128)
    messages: list[ChatMessage] = Field(..., min_length=1, max_length=64)
    temperature: Optional[StrictFloat] = Field(None, ge=0.0, le=2.0)
    top_p: Optional[StrictFloat] = Field(None, gt=0.0, le=1.0)
    max_tokens: Optional[StrictInt] = Field(None, ge=1, le=8192)
    max_completion_tokens: Optional[StrictInt] = Field(None, ge=1, le=8192)
    seed: Optional[StrictInt] = Field(None, ge=0, le=2**63 - 1)
    n: StrictInt = 1
    stream: StrictBool = False  # true: OpenAI's chat.completion.chunk events (server.streaming.chat_chunks)
    stream_options: Optional[StreamOptions] = None
    # APIVOT extensions, sent with the openai client's extra_body=
    mode: Optional[Mode] = None
    max_reasoning_tokens: Optional[StrictInt] = Field(None, ge=1, le=8192)


class AssistantMessage(BaseModel):
    role: Literal["assistant"] = "assistant"
    content: str


class Choice(BaseModel):
    index: int = 0
    message: AssistantMessage
    finish_reason: Literal["stop", "length"]


class CompletionTokensDetails(BaseModel):
    reasoning_tokens: int


class ChatUsage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int
    completion_tokens_details: CompletionTokensDetails


class ChatCompletion(BaseModel):
    id: str
    object: Literal["chat.completion"] = "chat.completion"
    created: int
    model: str
    system_fingerprint: str  # the checkpoint's content hash
    choices: list[Choice]
    usage: ChatUsage


class ModelCard(BaseModel):
    id: str
    object: Literal["model"] = "model"
    created: int = 0
    owned_by: str = "apivot"


class ModelList(BaseModel):
    object: Literal["list"] = "list"
    data: list[ModelCard]


# -- reading the seed's prompt back into the contract's fields ------------------------------------------------------


def read_prompt(text: str) -> dict:
    """The contract fields of a prompt filled from either template (planner.prompts.parse_prompt); 422 otherwise."""
    try:
        fields = parse_prompt(text)
    except PromptParseError as exc:
        raise ApiError(422, "unrecognized_prompt", str(exc), field="messages") from None
    fields.pop("style")
    fields.pop("template")
    # The prompt is text; the request model's numbers are strict, so the numerals are read here (a value that is
    # not a numeral stays text, and the model names its field).
    fields["n_arms"] = _numeral(fields["n_arms"])
    for obj in fields["objects"]:
        obj["point"] = [_numeral(c) for c in obj["point"]]
    return fields


def _numeral(text: str) -> Union[int, float, str]:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _prompt_and_image(messages: list[ChatMessage]) -> tuple[str, str]:
    user = [m for m in messages if m.role == "user"]
    if not user:
        raise ApiError(422, "invalid_request", "no user message", field="messages")
    content = user[-1].content
    parts = [ContentPart(type="text", text=content)] if isinstance(content, str) else (content or [])
    text = "\n".join(p.text or "" for p in parts if p.type == "text")
    images = [p.image_url.url for m in user for p in (m.content if isinstance(m.content, list) else []) if p.image_url]
    if len(images) != 1:
        raise ApiError(422, "invalid_request", f"expected exactly one image_url part, got {len(images)}", "messages")
    if not images[0].startswith("data:"):
        raise ApiError(400, "unsupported_feature", "image_url must be a data: URL; this server downloads nothing",
                       field="messages")
    return text, images[0]


# -- routes ---------------------------------------------------------------------------------------------------------


@router.get("/models", response_model=ModelList, responses=error_responses(401, 503))
async def list_models(request: Request) -> ModelList:
    """The hosted planners, as OpenAI model cards."""
    service = request.app.state.service
    service.require_ready()
    return ModelList(data=[ModelCard(id=name) for name in service.workers])


@router.post(
    "/chat/completions",
    response_model=ChatCompletion,
    responses=error_responses(400, 401, 404, 408, 413, 415, 422, 503, 504),
    dependencies=[Depends(require_json)],
)
async def chat_completions(body: ChatCompletionRequest, request: Request) -> ChatCompletion:
    """One planner call in OpenAI's chat shape: `model` names the planner, the message holds the seed's prompt."""
    if body.n != 1:
        raise ApiError(400, "unsupported_feature", "only n=1 is supported", field="n")
    service = request.app.state.service
    state = request_state(request.scope)
    state["planner"] = body.model
    text, image = _prompt_and_image(body.messages)
    fields = read_prompt(text)
    options = {
        "temperature": body.temperature,
        "top_p": body.top_p,
        "max_new_tokens": body.max_completion_tokens or body.max_tokens,
        "seed": body.seed,
        "mode": body.mode,
        "max_reasoning_tokens": body.max_reasoning_tokens,
    }
    try:
        plan_request = PlanRequest.model_validate(
            {"planner": body.model, "image": image, **fields, **{k: v for k, v in options.items() if v is not None}}
        )
    except ValidationError as exc:
        error = validation_error(exc.errors())
        raise ApiError(422, error.code, f"from the prompt: {error.message}", field=error.field) from None
    watch = functools.partial(disconnected, request.receive)
    if body.stream:
        events = await open_plan_stream(service, plan_request, state["request_id"], watch)
        include_usage = bool(body.stream_options and body.stream_options.include_usage)
        return chat_chunks(events, completion_id=f"chatcmpl-{state['request_id']}", model=body.model,
                           include_usage=include_usage, usage_of=lambda plan: _usage(plan).model_dump())
    plan = await service.plan(plan_request, state["request_id"], watch)
    return ChatCompletion(
        id=f"chatcmpl-{plan.id}",
        created=int(time.time()),
        model=plan.planner,
        system_fingerprint=plan.checkpoint.hash,
        choices=[Choice(message=AssistantMessage(content=plan.trace), finish_reason=plan.finish_reason)],
        usage=_usage(plan),
    )


def _usage(plan: PlanResponse) -> ChatUsage:
    return ChatUsage(
        prompt_tokens=plan.usage.prompt_tokens,
        completion_tokens=plan.usage.completion_tokens,
        total_tokens=plan.usage.prompt_tokens + plan.usage.completion_tokens,
        completion_tokens_details=CompletionTokensDetails(reasoning_tokens=plan.usage.reasoning_tokens),
    )
