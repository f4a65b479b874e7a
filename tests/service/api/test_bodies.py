"""The byte count of a body's users, servers and links (service.api.bodies.count_entries), and
the 413 it gives before any parse."""

from __future__ import annotations

import json

import pytest

from service.api.bodies import EntryCounts, count_entries, count_entries_if_large, parse_first, parsed_counts
from service.api.schemas import AllocateRequest
from service.infra.settings import Settings
from tests.service.api.payloads import dense_body, sparse_from_dense

# Ids made of the bytes the count must not take for structure.
TRICKY_IDS = ["a{[", 'q"]}', "back\\", '\\"', "users", '"servers":[', "x,y", "}{"]


def tricky_sparse_cell(users: int, servers: int) -> dict:
    """A sparse cell whose ids hold brackets, quotes, backslashes and key names (the count reads
    no ids, so the links keep the old ones)."""
    body = sparse_from_dense(dense_body(users, servers))
    for index, user in enumerate(body["users"]):
        user["id"] = f"{TRICKY_IDS[index % len(TRICKY_IDS)]}{index}"
    for index, server in enumerate(body["servers"]):
        server["id"] = f"{TRICKY_IDS[-1 - index % len(TRICKY_IDS)]}{index}"
    return body


@pytest.mark.parametrize(
    "layout", [{"separators": (",", ":")}, {"indent": 2}, {}], ids=["compact", "indented", "spaced"]
)
def test_counts_equal_the_parsed_lengths(layout):
    sparse, dense = tricky_sparse_cell(9, 4), dense_body(7, 3)
    for body, expected in [
        (sparse, EntryCounts(9, 4, len(sparse["links"]), False)),
        (dense, EntryCounts(7, 3, 21, True)),
        ({"cells": [sparse, dense]}, EntryCounts(16, 7, len(sparse["links"]) + 21, True)),
    ]:
        assert count_entries(json.dumps(body, **layout).encode()) == expected


def test_objects_nested_in_an_entry_are_not_entries():
    body = {"users": [{"id": "a", "x": {"y": [{}]}}, {}], "servers": [], "links": [[{}], {}]}
    assert count_entries(json.dumps(body).encode()) == EntryCounts(2, 0, 1, False)


def test_a_small_body_is_not_scanned():
    settings = Settings(max_users=20, max_servers=20, max_links=100)
    assert count_entries_if_large(json.dumps(dense_body(3, 2)).encode(), settings) is None
    assert count_entries_if_large(json.dumps(dense_body(30, 2)).encode(), settings) == EntryCounts(30, 2, 60, True)


def test_a_body_over_the_limits_is_refused_before_it_is_parsed(make_client):
    """Entries that would not even validate: the parse would answer 422 for every one of them,
    so a 413 shows the limit was checked from the bytes first."""
    client = make_client(max_users=4, max_servers=3, max_links=11)
    single = client.post("/allocate", json={"users": [{}] * 50, "servers": [{}], "links": []})
    assert single.status_code == 413, single.text
    assert single.json()["error"]["details"][0]["field"] == "users"
    batch = client.post("/allocate/batch", json={"cells": [{"users": [{}] * 3, "servers": [{}] * 4, "links": []}] * 2})
    assert batch.status_code == 413, batch.text
    assert {detail["field"] for detail in batch.json()["error"]["details"]} == {"cells"}
    assert "the batch has 8 servers in all" in batch.text


@pytest.mark.parametrize(
    "body",
    [
        tricky_sparse_cell(9, 4),
        dense_body(7, 3),
        {**dense_body(3, 2), "channel_gains": [[0.5], [], [0.1, 0.2, 0.3]]},
        {**sparse_from_dense(dense_body(4, 2)), "channel_gains": [[1.0, 2.0]] * 4},
        {**dense_body(3, 2), "channel_gains": []},
        {**sparse_from_dense(dense_body(3, 2)), "links": None},
        {**dense_body(3, 2), "links": [], "channel_gains": None},
    ],
    ids=["tricky sparse", "dense", "ragged with an empty row", "both forms", "no rows", "null links", "null matrix"],
)
def test_counts_from_the_parse_equal_the_byte_counts(body):
    """A body parsed before it is counted (bodies.parse_first) is refused with the same
    numbers, so the same 413 message, as one counted from its bytes."""
    parsed = AllocateRequest.model_validate(body)
    counts = parsed_counts(len(parsed.users), len(parsed.servers), parsed.links, parsed.channel_gains)
    assert counts == count_entries(json.dumps(body).encode())


def test_a_large_body_is_parsed_first_a_huge_one_counted_first():
    settings = Settings(max_users=20, max_servers=10, max_links=100)
    assert parse_first(json.dumps(sparse_from_dense(dense_body(20, 5))).encode(), settings)
    assert not parse_first(json.dumps({"users": [{"id": "u", "task_size": 1.0}] * 200}).encode(), settings)
    # More objects than a legal cell holds, each of which would be a 422 detail: counted first.
    assert not parse_first(json.dumps({"users": [{}] * 200}).encode(), settings)


@pytest.mark.parametrize("sparse", [False, True])
def test_a_valid_body_over_the_limits_parsed_first_is_the_same_413(make_client, sparse):
    client = make_client(max_users=40, max_servers=40, max_links=60)
    body = dense_body(30, 3)
    body = sparse_from_dense(body) if sparse else body
    answer = client.post("/allocate", json={**body, "solver": "no-such-solver"})
    assert answer.status_code == 413, answer.text  # the limits come before the solver's name
    field = "links" if sparse else "channel_gains"
    entries = len(body["links"]) if sparse else 90
    assert answer.json()["error"]["details"] == [
        {"field": field, "message": f"{field} has {entries} entries, the limit is 60"}
    ]
