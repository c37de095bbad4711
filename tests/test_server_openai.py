"""POST /v1/chat/completions with the official openai client against the real server: the same planners, the same
path as /plan, the seed's prompts read back into the contract's fields."""

import httpx
import openai
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apivot_client.models import PRIMITIVE_OPS, SceneObject
from planner.prompts import build_prompt
from server.errors import ApiError
from server.openai_compat import read_prompt

from test_server_common import GOAL, OBJECTS, RANDOM_CHECKPOINT, plan_body, png_b64, serve

CONSTRAINTS = ["minifridge_1 door is closed", "bowl_2 is on counter_1"]


@pytest.fixture(scope="module")
def server():
    with serve(RANDOM_CHECKPOINT, f"floor={RANDOM_CHECKPOINT}", api_key="sk-local") as server:
        yield server


@pytest.fixture(scope="module")
def client(server):
    return openai.OpenAI(base_url=server.url + "/v1", api_key="sk-local", max_retries=0)


def _messages(prompt: str, image_url: str = "data:image/png;base64," + png_b64()) -> list[dict]:
    return [
        {"role": "system", "content": "You are a planner."},
        {"role": "user", "content": [{"type": "text", "text": prompt}, {"type": "image_url", "image_url": {"url": image_url}}]},
    ]


def _prompt(style: str = "text", **fields) -> str:
    objects = [SceneObject.model_validate(o) for o in OBJECTS]
    return build_prompt(style, goal=GOAL, objects=objects, constraints=CONSTRAINTS, **fields)


def test_chat_completion_is_the_plan_of_the_same_request(server, client):
    completion = client.chat.completions.create(model="floor", messages=_messages(_prompt()), seed=4, temperature=0)
    plan = httpx.post(
        server.url + "/plan",
        json=plan_body(planner="floor", seed=4, constraints=CONSTRAINTS),
        headers=AUTH,
    ).json()
    choice = completion.choices[0]
    assert choice.message.role == "assistant" and choice.message.content == plan["trace"]
    assert choice.finish_reason == "stop" and completion.model == "floor"
    assert completion.system_fingerprint == plan["checkpoint"]["hash"]
    assert completion.usage.completion_tokens == 0 and completion.usage.completion_tokens_details.reasoning_tokens == 0
    assert completion.id.startswith("chatcmpl-")


def test_both_prompt_styles_and_extensions_are_accepted(client):
    for style in ("text", "apivot"):
        completion = client.chat.completions.create(
            model="random",
            messages=_messages(_prompt(style, n_arms=2, actions=["pick", "place"])),
            max_tokens=64,
            extra_body={"mode": "never", "max_reasoning_tokens": 32},
        )
        lines = completion.choices[0].message.content.splitlines()[1:]
        assert lines and all(line.startswith(("pick(", "place(")) for line in lines)


def test_models_lists_the_hosted_planners(client):
    assert [m.id for m in client.models.list()] == ["random", "floor"]


def test_errors_arrive_as_the_openai_clients_own_exceptions(server, client):
    with pytest.raises(openai.NotFoundError):
        client.chat.completions.create(model="gpt-9", messages=_messages(_prompt()))
    with pytest.raises(openai.UnprocessableEntityError, match="planning prompts"):
        client.chat.completions.create(model="random", messages=_messages("Plan something nice."))
    with pytest.raises(openai.UnprocessableEntityError, match="exactly one image"):
        client.chat.completions.create(model="random", messages=[{"role": "user", "content": _prompt()}])
    with pytest.raises(openai.BadRequestError, match="data: URL"):
        client.chat.completions.create(model="random", messages=_messages(_prompt(), "https://example.com/a.png"))
    with pytest.raises(openai.BadRequestError, match="not valid base64"):
        client.chat.completions.create(model="random", messages=_messages(_prompt(), "data:image/png;base64,@@"))
    with pytest.raises(openai.AuthenticationError):
        openai.OpenAI(base_url=server.url + "/v1", api_key="wrong", max_retries=0).models.list()


AUTH = {"Authorization": "Bearer sk-local"}
RAW_CASES = [
    ("no-model", {"messages": [{"role": "user", "content": "x"}]}, 422, "missing_field", "model"),
    ("no-messages", {"model": "random", "messages": []}, 422, "invalid_request", "messages"),
    ("content-a-number", {"model": "random", "messages": [{"role": "user", "content": 5}]}, 422, "invalid_request",
     "messages.0.content.str"),
    ("image-part-without-url", {"model": "random", "messages": [{"role": "user", "content": [{"type": "image_url"}]}]},
     422, "invalid_request", "messages"),
    ("no-user-message", {"model": "random", "messages": [{"role": "system", "content": "x"}]}, 422, "invalid_request",
     "messages"),
    ("n-2", {"model": "random", "n": 2, "messages": [{"role": "user", "content": "x"}]}, 400, "unsupported_feature",
     "n"),
    ("temperature-9", {"model": "random", "temperature": 9, "messages": [{"role": "user", "content": "x"}]}, 422,
     "invalid_request", "temperature"),
]


@pytest.mark.parametrize("body,status,code,field", [c[1:] for c in RAW_CASES], ids=[c[0] for c in RAW_CASES])
def test_bad_chat_requests_get_the_error_body(server, body, status, code, field):
    response = httpx.post(server.url + "/v1/chat/completions", json=body, headers=AUTH)
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert (error["code"], error["field"]) == (code, field) and error["message"]


def test_a_prompt_whose_objects_break_the_schema_names_the_field(server):
    objects = [SceneObject(name="bowl_1", point=(10, 10))]
    prompt = build_prompt("text", goal=GOAL, objects=objects).replace("bowl_1: [10, 10]", "bowl_1: [10, 5000]")
    response = httpx.post(server.url + "/v1/chat/completions", headers=AUTH,
                          json={"model": "random", "messages": _messages(prompt)})
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "objects.0.point.1"
    assert response.json()["error"]["message"].startswith("from the prompt:")


names = st.lists(st.from_regex(r"[a-z]{1,8}_[0-9]{1,2}", fullmatch=True), min_size=1, max_size=5, unique=True)
facts = st.lists(st.from_regex(r"[a-z_0-9]{1,10}( [a-z_0-9]{1,10}){1,4}", fullmatch=True), max_size=4)


@settings(max_examples=40, deadline=None)
@given(
    style=st.sampled_from(["text", "apivot"]),
    goal=st.from_regex(r"[A-Za-z][A-Za-z0-9_ ,.]{0,60}[a-z.]", fullmatch=True),
    object_names=names,
    constraints=facts,
    n_arms=st.integers(1, 4),
    ops=st.none() | st.lists(st.sampled_from(PRIMITIVE_OPS), min_size=1, max_size=3, unique=True),
    data=st.data(),
)
def test_read_prompt_inverts_build_prompt(style, goal, object_names, constraints, n_arms, ops, data):
    points = [data.draw(st.tuples(st.integers(0, 1000), st.integers(0, 1000))) for _ in object_names]
    objects = [SceneObject(name=n, point=p) for n, p in zip(object_names, points)]
    prompt = build_prompt(style, goal=goal, objects=objects, constraints=constraints, n_arms=n_arms, actions=ops)
    fields = read_prompt(prompt)
    assert fields["goal"] == goal and int(fields["n_arms"]) == n_arms
    assert fields["constraints"] == constraints
    assert fields["actions"] == (ops or list(PRIMITIVE_OPS))
    assert [(o["name"], tuple(map(float, o["point"]))) for o in fields["objects"]] == [
        (o.name, o.point) for o in objects
    ]


def test_read_prompt_rejects_other_text():
    with pytest.raises(ApiError) as error:
        read_prompt("What is in the fridge?")
    assert (error.value.status_code, error.value.code, error.value.field) == (422, "unrecognized_prompt", "messages")
