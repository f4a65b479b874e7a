"""The msgspec structs generated from the request models (service.api.fast_schemas) and the
fast parse of /allocate and of /allocate/batch (service.api.bodies.parse_cell, decode_batch):
they cover every field of the models, accept exactly the bodies pydantic accepts, with the
same values, and a refused body gets pydantic's own 422."""

from __future__ import annotations

import json
from typing import Annotated, Any, get_args, get_type_hints

import msgspec
import orjson
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, Field, field_validator
from pydantic_core import PydanticUndefined
from typing_extensions import TypedDict, is_typeddict

from service.api.allocate import RawBatch, read_cell
from service.api.bodies import decode_batch, parse_body, parse_cell
from service.api.errors import ApiError
from service.api.fast_schemas import FastCell, NoFastForm, struct_of
from service.api.scenarios import read_scenario
from service.api.schemas import AllocateRequest, RequestModel
from service.infra.settings import Settings
from tests.service.api.payloads import dense_body, sparse_from_dense


def _models_in(annotation: Any) -> list[Any]:
    """The request models (BaseModels and TypedDicts) an annotation holds, at any depth."""
    if (isinstance(annotation, type) and issubclass(annotation, BaseModel)) or is_typeddict(annotation):
        return [annotation]
    return [model for arg in get_args(annotation) for model in _models_in(arg)]


def _model_fields(model: Any) -> dict[str, tuple[Any, Any]]:
    """Each field's (annotation, default) of a BaseModel or a TypedDict (whose keys are all required)."""
    if is_typeddict(model):
        return {name: (hint, msgspec.NODEFAULT) for name, hint in get_type_hints(model, include_extras=True).items()}
    return {
        name: (field.annotation, msgspec.NODEFAULT if field.default is PydanticUndefined else field.default)
        for name, field in model.model_fields.items()
    }


def test_the_structs_cover_every_field_of_the_models():
    """Every field of AllocateRequest and of the models in it, at any depth, is a struct field
    with the same name and default: a field added to schemas.py is in the fast path too."""
    pending, seen = [AllocateRequest], set()
    while pending:
        model = pending.pop()
        seen.add(model)
        fields = _model_fields(model)
        struct_fields = {field.name: field for field in msgspec.structs.fields(struct_of(model))}
        assert struct_fields.keys() == fields.keys(), model
        for name, (annotation, default) in fields.items():
            assert struct_fields[name].default == default, (model, name)
            assert struct_fields[name].encode_name == name
            pending += [inner for inner in _models_in(annotation) if inner not in seen]
    assert {model.__name__ for model in seen} == {
        "AllocateRequest",
        "UserIn",
        "ServerIn",
        "LinkIn",
        "ParamsIn",
        "WarmStartIn",
    }
    assert struct_of(AllocateRequest) is FastCell


class _Validated(RequestModel):
    size: float

    @field_validator("size")
    @classmethod
    def _positive(cls, value: float) -> float:
        return value


class _Aliased(RequestModel):
    size: float = Field(alias="Size")


class _Patterned(RequestModel):
    name: Annotated[str, Field(pattern="^a")]


class _Lax(BaseModel):
    size: float


class _Nested(RequestModel):
    inner: list[_Lax]


class _IntField(RequestModel):
    count: int


class _LaxLink(TypedDict):
    user: str


@pytest.mark.parametrize("model", [_Validated, _Aliased, _Patterned, _Lax, _Nested, _IntField, _LaxLink])
def test_a_rule_the_structs_cannot_express_fails_their_generation(model):
    with pytest.raises(NoFastForm):
        struct_of(model)


# -- Agreement on generated bodies ------------------------------------------------------------

ANY_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)
# Numbers either parser may take for a positive float; json.dumps writes ints of any size.
POSITIVE = st.one_of(
    st.floats(min_value=0, exclude_min=True, allow_infinity=False),
    st.integers(min_value=1, max_value=2**80),
    st.sampled_from([5e-324, 1.7976931348623157e308, 600_000, 600_000.000001, 2**64]),
)
GAIN = st.one_of(POSITIVE, st.sampled_from([0, 0.0, -0.0]))
IDS = st.one_of(st.sampled_from(["u0", "u1", "s0", "s1"]), st.text(min_size=1, max_size=130))
# What a mutation puts in place of a value: json.dumps writes nan and inf as NaN and Infinity.
NASTY = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.sampled_from([0, -0.0, -1, 10**400, -(10**400), "", "1", "x" * 129, True, False, None, [], {}]),
    IDS,
    ANY_JSON,
)


def objects(required: dict, optional: dict | None = None) -> st.SearchStrategy:
    return st.fixed_dictionaries(required, optional=optional or {})


USERS = st.lists(
    objects({"id": IDS, "task_size": POSITIVE}, {"local_cpu": st.none() | POSITIVE}), min_size=1, max_size=4
)
SERVERS = st.lists(objects({"id": IDS, "cpu": POSITIVE}), min_size=1, max_size=3)
# Both link forms, neither, ragged rows and unknown ids parse: read_scenario refuses them.
LINKS = st.lists(objects({"user": IDS, "server": IDS, "gain": GAIN}), max_size=5)
GAINS = st.lists(st.lists(GAIN, max_size=4), max_size=4)
PARAM_NAMES = ("bandwidth", "noise_power", "cycles_per_bit", "p_max")
WARM_START = st.lists(objects({"user": IDS, "server": st.none() | IDS}), max_size=3)
VALID_CELLS = objects(
    {"users": USERS, "servers": SERVERS},
    {
        "channel_gains": st.none() | GAINS,
        "links": st.none() | LINKS,
        "params": st.none() | objects({}, dict.fromkeys(PARAM_NAMES, POSITIVE)),
        "solver": st.sampled_from(["lognn", "ga", ""]) | st.text(max_size=3),
        "model_version": st.none() | IDS,
        "time_budget_ms": st.none() | POSITIVE,
        "warm_start": st.none() | WARM_START,
    },
)


def _places(value: Any) -> list[tuple[Any, Any]]:
    """Every (container, key or index) of a JSON value, at any depth."""
    places: list[tuple[Any, Any]] = []
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, inner in items:
        places += [(value, key), *_places(inner)]
    return places


@st.composite
def cells(draw) -> dict:
    """A cell both parsers accept, then as often as not one to three mutations: a value
    replaced by a wrong one, a field or an item removed, an unknown field added."""
    body = draw(VALID_CELLS)
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 1, 2, 3]))):
        container, key = draw(st.sampled_from(_places(body)))
        action = draw(st.sampled_from(["replace", "replace", "remove", "add"]))
        if action == "replace":
            container[key] = draw(NASTY)
        elif action == "remove":
            del container[key]
        elif isinstance(container, dict):
            container[draw(st.sampled_from(["extra", "ID", "gains", *PARAM_NAMES]))] = draw(NASTY)
    return body


# Bodies of long ids and several cells now and then overrun hypothesis's buffer: those are
# dropped, which is no reason to fail (nor is a slow example on a shared machine).
LARGE_AND_SLOW = [HealthCheck.too_slow, HealthCheck.data_too_large]


def _values(parsed: Any) -> bytes:
    """Every field's value, types included (1 and 1.0 differ), of either parsed form."""
    values = parsed.model_dump() if isinstance(parsed, BaseModel) else msgspec.to_builtins(parsed)
    return orjson.dumps(values, option=orjson.OPT_SORT_KEYS)


def _pydantic(raw: bytes) -> AllocateRequest | ApiError:
    try:
        return parse_body(raw, AllocateRequest)
    except ApiError as error:
        return error


def assert_parsers_agree(raw: bytes) -> None:
    """msgspec accepts ``raw`` exactly when pydantic does, with the same values, and
    parse_cell refuses what they refuse with pydantic's error."""
    expected = _pydantic(raw)
    try:
        fast: Any = msgspec.json.decode(raw, type=FastCell)
    except Exception as error:  # parse_cell sends every refusal to pydantic
        assert isinstance(expected, ApiError), f"msgspec refused a body pydantic accepts: {error}"
        with pytest.raises(ApiError) as refused:
            parse_cell(raw)
        assert (refused.value.status, refused.value.message) == (expected.status, expected.message)
        assert refused.value.details == expected.details
        return
    assert not isinstance(expected, ApiError), f"msgspec accepted a body pydantic refuses: {expected.details}"
    assert _values(fast) == _values(expected)
    assert isinstance(parse_cell(raw), msgspec.Struct)


@given(cells())
@settings(max_examples=1500, deadline=None, suppress_health_check=LARGE_AND_SLOW, database=None)
@example(dense_body(3, 2))
@example(sparse_from_dense(dense_body(3, 2, params={"p_max": 2}, warm_start=[{"user": "u0", "server": None}])))
@example({**dense_body(2, 2), "links": []})
@example({"users": [{"id": "u", "task_size": True}], "servers": [{"id": "s", "cpu": 1}], "links": []})
def test_both_parsers_accept_the_same_bodies_with_the_same_values(body):
    assert_parsers_agree(json.dumps(body).encode())


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"[]",
        b"null",
        b"{",
        b'{"users": [], "servers": []}',
        b'{"users": [{"id": "u", "task_size": NaN}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"id": "u", "task_size": 1e400}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"id": "\\ud800", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"id": "u", "task_size": 1, "task_size": "1"}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"id": "u", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}]} x',
        b'{"users": [{"id": "u", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}], "links": [[[[[[1]]]]]]}',
        b'\xef\xbb\xbf{"users": [{"id": "u", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"id": "\xff", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}]}',
        b'{"users": [{"\\u0069d": "\\u00e9\\n", "task_size": 1.0e0}], "servers": [{"id": "s", "cpu": 1E-3}], "links": []}',
        b'{"users": [{"id": "u", "task_size": 01}], "servers": [{"id": "s", "cpu": 1}], "links": []}',
        b'{"users": [{"id": "u", "task_size": 1.}], "servers": [{"id": "s", "cpu": 1}], "links": []}',
        b' \n{"users": [{"id": "u", "task_size": 1}], "servers": [{"id": "s", "cpu": 1}], "links": []}\n',
    ],
    ids=lambda raw: raw[:40].decode("utf-8", "replace"),
)
def test_both_parsers_agree_on_malformed_bytes(raw):
    assert_parsers_agree(raw)


# -- Batches -----------------------------------------------------------------------------------


def _cells_of_todays_path(raw: bytes) -> list[AllocateRequest] | None:
    """A batch's cells as the batch route reads them when msgspec does not: the envelope, then
    each cell on its own; None when the envelope or any cell is refused."""
    try:
        envelope = parse_body(raw, RawBatch)
        return [read_cell(cell, f"cells[{index}].") for index, cell in enumerate(envelope.cells)]
    except ApiError:
        return None


@st.composite
def batches(draw) -> dict:
    """A batch of generated cells; now and then with an unknown field or no cells."""
    body: dict[str, Any] = {"cells": draw(st.lists(cells(), min_size=1, max_size=3))}
    mutation = draw(st.sampled_from([None, None, None, None, "extra", "empty", "not a list"]))
    if mutation == "extra":
        body["extra"] = draw(NASTY)
    elif mutation == "empty":
        body["cells"] = []
    elif mutation == "not a list":
        body["cells"] = draw(NASTY)
    return body


@given(batches())
@settings(max_examples=500, deadline=None, suppress_health_check=LARGE_AND_SLOW, database=None)
@example({"cells": [dense_body(3, 2), sparse_from_dense(dense_body(2, 2))]})
@example({"cells": [dense_body(3, 2), {**dense_body(2, 2), "solver": 1}]})
def test_a_batch_is_decoded_whole_exactly_when_every_cell_is_valid(body):
    """decode_batch reads a batch whole exactly when the batch route's cell-by-cell reading
    accepts every cell, with the same values; else that reading runs, as before."""
    raw = json.dumps(body).encode()
    expected, decoded = _cells_of_todays_path(raw), decode_batch(raw)
    assert (decoded is None) == (expected is None)
    if decoded is not None and expected is not None:
        assert [_values(cell) for cell in decoded] == [_values(cell) for cell in expected]


# -- One builder for both forms ----------------------------------------------------------------


def _both_forms(body: dict) -> tuple[AllocateRequest, Any]:
    raw = json.dumps(body).encode()
    return AllocateRequest.model_validate_json(raw), msgspec.json.decode(raw, type=FastCell)


def _built(cell: Any) -> Any:
    """What read_scenario makes of a cell: its solve request's tensors and options and the ids, or its error."""
    try:
        parsed = read_scenario(cell, Settings())
    except ApiError as error:
        return error.status, error.message, error.details
    request, scenario = parsed.request, parsed.scenario
    tensors = [scenario.task_size, scenario.cpu, scenario.local_cpu, scenario.link_user, scenario.link_server]
    tensors += [
        scenario.gain,
        parsed.link_origin,
        request.warm_start if request.warm_start is not None else torch.empty(0),
    ]
    options = (request.solver, request.model_version, request.time_budget_s, scenario.params)
    return [t.tolist() for t in tensors], options, parsed.user_ids, parsed.unserved, parsed.user_positions


def _sparse(body: dict, **changes: Any) -> dict:
    return {**sparse_from_dense(body), **changes}


BUILDER_CELLS = {
    "dense": dense_body(5, 3),
    "sparse, options": _sparse(
        dense_body(5, 3),
        params={"p_max": 2, "bandwidth": 3},
        solver="ga",
        model_version="v1",
        time_budget_ms=20,
        warm_start=[{"user": "u1", "server": "s2"}, {"user": "u3", "server": None}, {"user": "x", "server": "s0"}],
    ),
    "unserved and local": {
        "users": [
            {"id": "a", "task_size": 1},
            {"id": "b", "task_size": 2, "local_cpu": 3},
            {"id": "c", "task_size": 1},
        ],
        "servers": [{"id": "x", "cpu": 1}],
        "links": [{"user": "c", "server": "x", "gain": 0.5}, {"user": "a", "server": "x", "gain": 0}],
    },
    "unknown ends and a repeated pair": _sparse(
        dense_body(3, 2),
        links=[
            {"user": "u0", "server": "s0", "gain": 1},
            {"user": "u9", "server": "s0", "gain": 1},
            {"user": "u0", "server": "s9", "gain": 1},
            {"user": "u0", "server": "s0", "gain": 2},
        ],
    ),
    "repeated ids": {**dense_body(3, 2), "users": [{"id": "u", "task_size": 1}] * 3},
    "ragged": {**dense_body(3, 2), "channel_gains": [[0.5, 0.1], [0.2], [0.3, 0.4]]},
    "both forms": {**dense_body(3, 2), "links": []},
    "neither form": {key: value for key, value in dense_body(3, 2).items() if key != "channel_gains"},
}


@pytest.mark.parametrize("body", BUILDER_CELLS.values(), ids=BUILDER_CELLS.keys())
def test_the_builder_reads_both_forms_alike(body):
    """read_scenario makes the same solve request, ids and errors of a pydantic model (batch
    cells that msgspec refused, /finetune's scenarios) as of the struct of the same body."""
    model, struct = _both_forms(body)
    assert _built(struct) == _built(model)
