"""The package's names are imported on first use: each one listed must resolve, and no other."""

import importlib

import pytest

import service.jobs


@pytest.mark.parametrize("name", service.jobs.__all__)
def test_every_listed_name_resolves_to_its_module(name):
    home = importlib.import_module(f"service.jobs.{service.jobs._HOMES[name]}")
    assert getattr(service.jobs, name) is getattr(home, name)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        service.jobs.no_such_name  # noqa: B018
