"""Frozen dataclasses built at the cost of a plain object: the per-frame records of the pipeline."""

from __future__ import annotations

from dataclasses import MISSING, fields
from typing import Any, TypeVar

Record = TypeVar("Record", bound=type)


class _Factory:
    """The generated ``__init__``'s default of a field with a default factory (shown as dataclass shows it)."""

    def __repr__(self) -> str:
        return "<factory>"


_NOT_GIVEN = _Factory()


def fast_init(cls: Record) -> Record:
    """Give a ``@dataclass(frozen=True)`` class an ``__init__`` that writes the instance's ``__dict__``.

    A frozen dataclass's own ``__init__`` sets each field through ``object.__setattr__`` (its class's
    ``__setattr__`` refuses): ~0.25 us a field, 2.7 us for an estimate's eight against 0.8 written to the dict,
    and a followed frame builds about eight such records. The generated ``__init__`` takes the same arguments,
    in the same order, with the same defaults and default factories; the instances stay frozen (assignment
    still raises ``FrozenInstanceError``), compare, print, pickle and ``dataclasses.replace`` as before.
    For classes whose fields are all ``init`` fields, positional or keyword, with no ``__post_init__`` (which the
    generated ``__init__`` would not call) and no ``__slots__`` (no dict to write).
    """
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"{cls.__name__}: fast_init is for frozen dataclasses")
    if hasattr(cls, "__post_init__") or "__slots__" in cls.__dict__:
        raise TypeError(f"{cls.__name__}: fast_init cannot call __post_init__ or fill __slots__")
    namespace: dict[str, object] = {"_NOT_GIVEN": _NOT_GIVEN}
    arguments, assignments = [], []
    for record_field in fields(cls):
        name = record_field.name
        if not record_field.init or record_field.kw_only or name in ("self", "_instance_dict"):
            raise TypeError(f"{cls.__name__}.{name}: fast_init takes plain init fields only")
        if record_field.default is not MISSING:
            namespace[f"_default_{name}"] = record_field.default
            arguments.append(f"{name}=_default_{name}")
            assignments.append(f"    _instance_dict[{name!r}] = {name}")
        elif record_field.default_factory is not MISSING:
            namespace[f"_factory_{name}"] = record_field.default_factory
            arguments.append(f"{name}=_NOT_GIVEN")
            assignments.append(f"    _instance_dict[{name!r}] = _factory_{name}() if {name} is _NOT_GIVEN else {name}")
        else:
            arguments.append(name)
            assignments.append(f"    _instance_dict[{name!r}] = {name}")
    source = (f"def __init__(self, {', '.join(arguments)}):\n    _instance_dict = self.__dict__\n"
              + "\n".join(assignments or ["    pass"]) + "\n")
    exec(source, namespace)  # noqa: S102 - the source is built above from the class's own field names
    init: Any = namespace["__init__"]
    init.__annotations__ = {**{f.name: f.type for f in fields(cls)}, "return": None}
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    cls.__init__ = init  # type: ignore[misc]
    return cls
