"""The soundness oracle's reading of a 422's field names (``cells[0].users[1].task_size``)."""

import pytest

from tests.reliability.soundness import field_exists

BODY = {
    "users": [{"id": "u0", "task_size": 1.0}, {"A0A": None, "a.b[1]": {"x": 1}}],
    "servers": [{"id": "s0", "cpu": 1.0}],
    "params": {"bandwidth": 0.0},
}


@pytest.mark.parametrize(
    "field",
    [
        "users",
        "users[0].task_size",
        "users[1].A0A",
        "users[1].a.b[1]",
        "users[1].a.b[1].x",
        "users[1].cycles_per_bit",
        "params.bandwidth",
        "params.p_max",
        "servers[0]",
        "channel_gains",
    ],
)
def test_a_place_of_the_body_is_found(field):
    assert field_exists(BODY, field)


@pytest.mark.parametrize(
    "field",
    [
        "users[2].task_size",
        "users[0].task_size.x",
        "users[1].A0A.y",
        "users[1].A.A",
        "channel_gains[0]",
        "servers[0].cpu[0]",
    ],
)
def test_a_place_not_in_the_body_is_not(field):
    assert not field_exists(BODY, field)


def test_params_left_to_their_defaults_are_a_place():
    assert field_exists({"users": []}, "params.p_max")
    assert not field_exists({"users": []}, "params.p_max.x")
