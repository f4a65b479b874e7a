"""msgspec structs generated at import from the request models of :mod:`.schemas`, for the fast parse of /allocate.

The pydantic models stay the one schema: /openapi.json and every error message come from
them. Each struct is built from its model's fields, their types and their constraints (bounds
and lengths), with the model's strict rules: unknown fields refused, finite numbers only, no
string or bool taken for a number, an int taken for a float. A model with anything the
structs cannot express (a validator, an alias, another constraint or config) fails the import
here, so the two cannot drift apart unnoticed. A body the structs refuse, for any reason, is
parsed by pydantic (:func:`service.api.bodies.parse_cell`) for its 422; a body they accept is
one the model accepts, with the same values (tests/service/api/test_fast_schemas.py).
"""

from __future__ import annotations

import functools
import sys
import types
from typing import Annotated, Any, Union, get_args, get_origin, get_type_hints

import annotated_types
import msgspec
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined
from typing_extensions import is_typeddict

from .schemas import AllocateRequest

_CONSTRAINTS: dict[type, str] = {
    annotated_types.Gt: "gt",
    annotated_types.Ge: "ge",
    annotated_types.Lt: "lt",
    annotated_types.Le: "le",
    annotated_types.MinLen: "min_length",
    annotated_types.MaxLen: "max_length",
}
# Bounds that refuse inf and nan (nan fails every comparison), as allow_inf_nan=False does.
_FINITE = sys.float_info.max
_NONE = type(None)


class NoFastForm(TypeError):
    """A request model holds something the generated structs cannot express."""


def _constraints(metadata: list[Any]) -> dict[str, Any]:
    """msgspec.Meta's arguments for pydantic's constraints (those of a Field() are its metadata)."""
    found: dict[str, Any] = {}
    for item in metadata:
        if isinstance(item, FieldInfo):
            found.update(_constraints(item.metadata))
        elif type(item) in _CONSTRAINTS:
            name = _CONSTRAINTS[type(item)]
            found[name] = getattr(item, name)
        else:
            raise NoFastForm(f"no fast form for the constraint {item!r}")
    return found


def _finite(constraints: dict[str, Any]) -> dict[str, Any]:
    lower = {} if {"gt", "ge"} & constraints.keys() else {"ge": -_FINITE}
    upper = {} if {"lt", "le"} & constraints.keys() else {"le": _FINITE}
    return {**lower, **upper, **constraints}


def _constrained(kind: Any, constraints: dict[str, Any]) -> Any:
    return Annotated[kind, msgspec.Meta(**constraints)] if constraints else kind


def _fast_type(annotation: Any, constraints: dict[str, Any] | None = None) -> Any:
    """The msgspec type of a pydantic field's type, with ``constraints`` on it."""
    constraints = constraints or {}
    origin = get_origin(annotation)
    if origin is Annotated:
        inner, *metadata = get_args(annotation)
        return _fast_type(inner, {**constraints, **_constraints(metadata)})
    if origin in (Union, types.UnionType) and not constraints:
        branches = tuple(_NONE if branch is _NONE else _fast_type(branch) for branch in get_args(annotation))
        return Union[branches]  # noqa: UP007 (the branches are only known here)
    if origin is list:
        (item,) = get_args(annotation)
        return _constrained(types.GenericAlias(list, (_fast_type(item),)), constraints)
    if annotation is float:
        return _constrained(float, _finite(constraints))
    if annotation is str:
        return _constrained(str, constraints)
    if not constraints and (
        (isinstance(annotation, type) and issubclass(annotation, BaseModel)) or is_typeddict(annotation)
    ):
        return struct_of(annotation)
    raise NoFastForm(f"no fast form for {annotation!r} with {constraints}")


def _check_config(name: str, config: Any) -> None:
    strict = config.get("extra") == "forbid" and config.get("strict") is True and config.get("allow_inf_nan") is False
    if not strict:
        raise NoFastForm(f"{name} must forbid extra fields, be strict and refuse inf and nan, as the structs do")


@functools.cache
def struct_of(model: Any) -> type[msgspec.Struct]:
    """The struct of a request model (a BaseModel or a TypedDict): its fields, their defaults, its rules."""
    fields = _typed_dict_fields(model) if is_typeddict(model) else _model_fields(model)
    # kw_only: a field with a default may come before one without, as in the model. gc=False:
    # a decoded body holds no reference cycles, and untracked structs are faster to build.
    return msgspec.defstruct(model.__name__, fields, kw_only=True, forbid_unknown_fields=True, gc=False)


def _typed_dict_fields(model: Any) -> list[tuple[Any, ...]]:
    _check_config(model.__name__, getattr(model, "__pydantic_config__", {}))
    if model.__required_keys__ != frozenset(model.__annotations__):
        raise NoFastForm(f"{model.__name__} has optional keys")
    return [(name, _fast_type(hint)) for name, hint in get_type_hints(model, include_extras=True).items()]


def _model_fields(model: type[BaseModel]) -> list[tuple[Any, ...]]:
    _check_config(model.__name__, model.model_config)
    decorators = model.__pydantic_decorators__
    if (
        decorators.validators
        or decorators.field_validators
        or decorators.root_validators
        or decorators.model_validators
    ):
        raise NoFastForm(f"{model.__name__} has validators")
    return [_struct_field(model.__name__, name, field) for name, field in model.model_fields.items()]


def _struct_field(model: str, name: str, field: FieldInfo) -> tuple[Any, ...]:
    """(name, type) of a required field, (name, type, default) of one with a default."""
    if field.alias is not None or field.validation_alias is not None or field.discriminator is not None:
        raise NoFastForm(f"{model}.{name} has an alias or a discriminator")
    kind = _fast_type(field.annotation, _constraints(field.metadata))
    if field.default_factory is not None:
        return name, kind, msgspec.field(default_factory=field.default_factory)  # type: ignore[arg-type]
    return (name, kind) if field.default is PydanticUndefined else (name, kind, field.default)


FastCell = struct_of(AllocateRequest)
