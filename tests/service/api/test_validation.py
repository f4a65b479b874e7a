import copy
import json

import pytest

from tests.service.api.payloads import dense_body, sparse_from_dense

BASE = dense_body(2, 2, seed=5)


def edited(edit) -> dict:
    body = copy.deepcopy(BASE)
    edit(body)
    return body


def sparse_edited(edit) -> dict:
    body = sparse_from_dense(copy.deepcopy(BASE))
    edit(body)
    return body


def set_path(body, path, value):
    target = body
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value


INVALID = [
    (
        "short row",
        edited(lambda b: b["channel_gains"][1].pop()),
        "channel_gains[1]",
        "channel_gains row 1 has 1 value, expected 2",
    ),
    (
        "missing row",
        edited(lambda b: b["channel_gains"].pop()),
        "channel_gains",
        "channel_gains has 1 row, expected 2",
    ),
    ("both link forms", edited(lambda b: b.update(links=[])), "links", "exactly one of channel_gains and links"),
    ("no link form", edited(lambda b: b.pop("channel_gains")), "channel_gains", "is required"),
    (
        "duplicate user id",
        edited(lambda b: set_path(b, ["users", 1, "id"], "u0")),
        "users[1].id",
        "users[1].id 'u0' repeats users[0].id",
    ),
    (
        "duplicate server id",
        edited(lambda b: set_path(b, ["servers", 1, "id"], "s0")),
        "servers[1].id",
        "servers[1].id 's0' repeats servers[0].id",
    ),
    (
        "zero task size",
        edited(lambda b: set_path(b, ["users", 0, "task_size"], 0)),
        "users[0].task_size",
        "users[0].task_size must be greater than 0, got 0",
    ),
    (
        "negative task size",
        edited(lambda b: set_path(b, ["users", 1, "task_size"], -1.5)),
        "users[1].task_size",
        "must be greater than 0, got -1.5",
    ),
    (
        "zero cpu",
        edited(lambda b: set_path(b, ["servers", 1, "cpu"], 0.0)),
        "servers[1].cpu",
        "servers[1].cpu must be greater than 0",
    ),
    (
        "negative dense gain",
        edited(lambda b: set_path(b, ["channel_gains", 0, 1], -0.1)),
        "channel_gains[0][1]",
        "channel_gains[0][1] must be greater than or equal to 0, got -0.1",
    ),
    (
        "negative sparse gain",
        sparse_edited(lambda b: set_path(b, ["links", 2, "gain"], -2)),
        "links[2].gain",
        "links[2].gain must be greater than or equal to 0",
    ),
    (
        "every user unserved",
        edited(lambda b: set_path(b, ["channel_gains"], [[0.0, 0.0] for _ in b["users"]])),
        "users",
        "every user of the cell is unserved (no usable link and no local_cpu): u0, u1",
    ),
    (
        "zero local cpu",
        edited(lambda b: set_path(b, ["users", 0, "local_cpu"], 0.0)),
        "users[0].local_cpu",
        "users[0].local_cpu must be greater than 0",
    ),
    (
        "negative time budget",
        edited(lambda b: b.update(time_budget_ms=-5)),
        "time_budget_ms",
        "time_budget_ms must be greater than 0",
    ),
    (
        "link to an unknown user",
        sparse_edited(lambda b: set_path(b, ["links", 0, "user"], "ghost")),
        "links[0].user",
        "links[0].user 'ghost' is not one of the users' ids",
    ),
    (
        "link to an unknown server",
        sparse_edited(lambda b: set_path(b, ["links", 1, "server"], "s9")),
        "links[1].server",
        "links[1].server 's9' is not one of the servers' ids",
    ),
    (
        "repeated link",
        sparse_edited(lambda b: b["links"].append(dict(b["links"][0]))),
        "links[4]",
        "links[4] repeats the pair ('u0', 's0') of links[0]",
    ),
    (
        "number as a string",
        edited(lambda b: set_path(b, ["users", 0, "task_size"], "0.4")),
        "users[0].task_size",
        "must be a valid number",
    ),
    ("unknown field", edited(lambda b: b.update(colour="red")), "colour", "colour is not a known field"),
    (
        "unknown nested field",
        edited(lambda b: set_path(b, ["servers", 0, "ram"], 4)),
        "servers[0].ram",
        "servers[0].ram is not a known field",
    ),
    ("missing users", edited(lambda b: b.pop("users")), "users", "users is required"),
    ("empty users", edited(lambda b: b.update(users=[])), "users", "at least 1 item"),
    ("empty id", edited(lambda b: set_path(b, ["users", 0, "id"], "")), "users[0].id", "at least 1 character"),
    ("numeric id", edited(lambda b: set_path(b, ["users", 0, "id"], 7)), "users[0].id", "must be a valid string"),
    (
        "unknown solver",
        edited(lambda b: b.update(solver="magic")),
        "solver",
        "solver 'magic' is unknown; known solvers: ",
    ),
    (
        "zero p_max",
        edited(lambda b: b.update(params={"p_max": 0})),
        "params.p_max",
        "params.p_max must be greater than 0",
    ),
    (
        "unknown param",
        edited(lambda b: b.update(params={"temperature": 3})),
        "params.temperature",
        "is not a known field",
    ),
    ("body is a list", [BASE], None, "the body must be an object"),
]


@pytest.mark.parametrize("body, field, message", [case[1:] for case in INVALID], ids=[case[0] for case in INVALID])
def test_invalid_input_is_422_naming_field_and_problem(client, body, field, message):
    response = client.post("/allocate", json=body)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "invalid_input"
    assert message in error["message"]
    if field is None:  # the whole body is at fault, no field: no details (docs/API.md, "Errors")
        assert error["details"] == []
    else:
        assert any(detail["field"] == field and message in detail["message"] for detail in error["details"])
    assert response.headers["X-Model-Version"] == "1"


def test_unknown_solver_lists_the_known_ones(client):
    message = client.post("/allocate", json=edited(lambda b: b.update(solver="magic"))).json()["error"]["message"]
    for known in ("lognn", "equal-split", "local-search"):
        assert known in message


RAW = [
    ("NaN literal", b'{"users": [{"id": "u0", "task_size": NaN}]}', "users[0].task_size", "finite number"),
    (
        "Infinity literal",
        json.dumps(BASE).replace(str(BASE["users"][1]["task_size"]), "Infinity").encode(),
        "users[1].task_size",
        "finite number",
    ),
    (
        "-Infinity gain",
        json.dumps(BASE).replace(str(BASE["channel_gains"][0][0]), "-Infinity").encode(),
        "channel_gains[0][0]",
        "finite number",
    ),
    (
        "overflowing number",
        json.dumps(BASE).replace(str(BASE["servers"][0]["cpu"]), "1e999").encode(),
        "servers[0].cpu",
        "finite number",
    ),
    ("not JSON", b"users=u1&servers=s1", None, "the body is not valid JSON"),
    ("truncated JSON", json.dumps(BASE).encode()[:-5], None, "the body is not valid JSON"),
    ("empty body", b"", None, "the body is not valid JSON"),
]


@pytest.mark.parametrize("raw, field, message", [case[1:] for case in RAW], ids=[case[0] for case in RAW])
def test_malformed_json_is_a_4xx_never_a_500(client, raw, field, message):
    response = client.post("/allocate", content=raw, headers={"Content-Type": "application/json"})
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert message in error["message"] or any(message in d["message"] for d in error["details"])
    if field is None:
        assert error["details"] == []
    else:
        assert any(detail["field"] == field for detail in error["details"])


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", None])
def test_wrong_content_type_is_415(client, content_type):
    headers = {"Content-Type": content_type} if content_type else {}
    response = client.post("/allocate", content=json.dumps(BASE).encode(), headers=headers)
    assert response.status_code == 415
    assert response.json()["error"]["code"] == "unsupported_media_type"


def test_json_with_a_charset_is_accepted(client):
    response = client.post(
        "/allocate", content=json.dumps(BASE).encode(), headers={"Content-Type": "application/json; charset=utf-8"}
    )
    assert response.status_code == 200


@pytest.mark.parametrize(
    "body, field",
    [
        (dense_body(5, 1), "users"),
        (dense_body(2, 4), "servers"),
        (dense_body(4, 3), "channel_gains"),
        (sparse_from_dense(dense_body(4, 3)), "links"),
    ],
    ids=["users", "servers", "dense links", "sparse links"],
)
def test_sizes_over_the_limits_are_413(make_client, body, field):
    client = make_client(max_users=4, max_servers=3, max_links=11)
    response = client.post("/allocate", json=body)
    assert response.status_code == 413, response.text
    error = response.json()["error"]
    assert error["code"] == "payload_too_large"
    assert error["details"][0]["field"] == field
    assert "the limit is" in error["message"]


def test_body_over_the_byte_limit_is_413_with_or_without_content_length(make_client):
    client = make_client(max_body_bytes=2048)
    raw = json.dumps(dense_body(40, 4)).encode()
    declared = client.post("/allocate", content=raw, headers={"Content-Type": "application/json"})
    chunked = client.post(
        "/allocate", content=iter([raw[:1000], raw[1000:]]), headers={"Content-Type": "application/json"}
    )
    assert declared.status_code == chunked.status_code == 413
    assert "2048 bytes" in declared.json()["error"]["message"]
    assert "2048 bytes" in chunked.json()["error"]["message"]


def test_bad_input_changes_no_state_and_the_service_keeps_answering(client):
    service = client.app.state.service
    for _, body, _, _ in INVALID:
        client.post("/allocate", json=body)
    for _, raw, _, _ in RAW:
        client.post("/allocate", content=raw, headers={"Content-Type": "application/json"})
    assert len(service.recent_traffic) == 0
    assert service.admission.in_flight == 0 and service.admission.waiting == 0
    assert client.post("/allocate", json=BASE).status_code == 200
    assert len(service.recent_traffic) == 1


def test_unknown_route_and_method_use_the_error_body(client):
    missing = client.get("/allocations")
    wrong_method = client.get("/allocate")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert wrong_method.status_code == 405 and wrong_method.json()["error"]["code"] == "method_not_allowed"
    assert missing.headers["X-Model-Version"] == wrong_method.headers["X-Model-Version"] == "1"


def test_a_user_without_a_link_or_device_cpu_is_unserved_not_rejected(client):
    dense = edited(lambda b: set_path(b, ["channel_gains", 1], [0.0, 0.0]))
    sparse = sparse_edited(lambda b: b.update(links=b["links"][:2]))
    for body in (dense, sparse):
        response = client.post("/allocate", json=body)
        assert response.status_code == 200, response.text
        answer = response.json()
        assert answer["unserved"] == ["u1"]
        assert {row["user"] for row in answer["allocations"]} == {"u0"}
        assert [user["id"] for user in answer["users"]] == ["u0"]
        assert answer["predicted_delay"]["served"] == 1
