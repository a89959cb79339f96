"""The config base: dict round trip, range checks and command-line flags for config dataclasses.

Every config is a (frozen) dataclass with a docstring under each field. ``Config`` gives it
``to_dict()`` (JSON-able: nested dataclasses become dicts, tuples lists, enums their values) and
``from_dict()`` (the inverse: nested dicts become their dataclasses, lists the declared tuples,
missing keys take defaults, an unknown key at any level is a one-line ``ConfigError`` naming
the key, the class and its valid keys). ``check_in`` / ``check_range`` are the ``__post_init__``
checks, raising ``ValueError("depth_m must be in (0, 1.2], got 3.0")``.

The command line is built from the same fields: ``add_flags(parser, GridConfig, "statistic",
"min_points")`` adds ``--statistic`` and ``--min-points`` with the field's type, default and
docstring as help; ``flag_values(GridConfig, args)`` gives back the parsed values by field name.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import enum
import inspect
import math
import textwrap
import typing
from collections.abc import Callable, Mapping
from functools import cache
from types import UnionType
from typing import Any, ClassVar, TypeVar

from pbdata.errors import PbdataError

T = TypeVar("T")


class ConfigError(PbdataError, ValueError):
    """A config dict or value that no config accepts: an unknown key, a bad scale name."""


class Config:
    """Mixin of the config dataclasses: ``to_dict`` / ``from_dict`` (module docstring)."""

    config_error: ClassVar[type[Exception]] = ConfigError
    """What ``from_dict`` raises for a bad dict (a package's own subclass of ConfigError)."""

    def to_dict(self) -> dict[str, Any]:
        """Nested JSON-able dict (tuples become lists, enums their values)."""
        return to_dict(self)

    @classmethod
    def from_dict(cls: type[T], d: Mapping[str, Any]) -> T:
        """Inverse of ``to_dict``; unknown keys at any level raise ConfigError; missing keys take defaults."""
        return from_dict(cls, d)


def to_dict(obj: Any) -> Any:
    """``obj`` as JSON-able values: dataclasses -> dicts (field order), tuples and lists -> lists, enums -> values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: type[T], d: Mapping[str, Any], where: str | None = None) -> T:
    """Build dataclass ``cls`` from ``d`` (the inverse of ``to_dict``), converting by the declared field types."""
    where = where or cls.__name__
    if not isinstance(d, Mapping):
        raise getattr(cls, "config_error", ConfigError)(f"{where} must be a mapping, got {type(d).__name__}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise getattr(cls, "config_error", ConfigError)(
            f"{where}: unknown keys {unknown}; {cls.__name__} takes {', '.join(names)}")
    hints = _hints(cls)
    return cls(**{k: _convert(hints[k], v, f"{where}.{k}") for k, v in d.items()})


@cache
def _hints(cls: type) -> dict[str, Any]:
    """Field types of ``cls`` with the string annotations resolved."""
    return typing.get_type_hints(cls)


def _convert(tp: Any, value: Any, where: str) -> Any:
    """``value`` (as ``to_dict`` wrote it) as declared type ``tp``: dataclasses, tuples, enums, optionals."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, UnionType):
        if value is None:
            return None
        kinds = [a for a in args if a is not type(None)]
        return _convert(kinds[0], value, where) if len(kinds) == 1 else value
    if dataclasses.is_dataclass(tp) and not isinstance(value, tp):
        return from_dict(tp, value, where)
    if origin is tuple and isinstance(value, (list, tuple)):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) == len(value):
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        return tuple(value)  # a wrong length: __post_init__ names it
    if isinstance(tp, type) and issubclass(tp, enum.Enum) and not isinstance(value, tp):
        parse = getattr(tp, "parse", None)
        return parse(value) if parse is not None else tp(value)
    return value


# --------------------------------------------------------------------------- range checks


def check_in(name: str, value: float, lo: float, hi: float, lo_open: bool = True, hi_open: bool = False) -> None:
    """Raise ValueError unless ``value`` lies in the interval (lo, hi] (brackets as given)."""
    ok_lo = value > lo if lo_open else value >= lo
    ok_hi = value < hi if hi_open else value <= hi
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok_lo and ok_hi):
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ValueError(f"{name} must be in {lb}{lo:g}, {hi:g}{rb}, got {value!r}")


def check_range(name: str, pair: tuple[float, float], lo: float, hi: float, lo_open: bool = False) -> None:
    """Raise ValueError unless ``pair`` is (low, high) with low <= high, both in [lo, hi]."""
    if not (isinstance(pair, tuple) and len(pair) == 2):
        raise ValueError(f"{name} must be a (low, high) pair, got {pair!r}")
    check_in(f"{name}[0]", pair[0], lo, hi, lo_open=lo_open)
    check_in(f"{name}[1]", pair[1], lo, hi, lo_open=lo_open)
    if pair[0] > pair[1]:
        raise ValueError(f"{name} must have low <= high, got {pair!r}")


# --------------------------------------------------------------------------- command-line flags


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls`` (and its dataclass bases), whitespace collapsed."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (e.g. a class made at run time): no help texts
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _dest(cls: type, name: str) -> str:
    return f"{cls.__qualname__}.{name}"


def add_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *names: str,
              flags: Mapping[str, str] | None = None, types: Mapping[str, Callable[[str], Any]] | None = None) -> None:
    """Add one flag per field ``names`` of dataclass ``cls`` to ``parser``.

    Flag ``--field-name`` (or ``flags[name]``), type from the annotation (int, float, str; an
    enum gives its values as choices; bool a switch) or ``types[name]``, default the field's
    default, help the field's docstring and default. ``flag_values(cls, args)`` reads them back.
    """
    flags, types = dict(flags or {}), dict(types or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints, docs = _hints(cls), field_docs(cls)
    for name in names:
        f = fields[name]
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise TypeError(f"{cls.__name__}.{name} has no default to give its flag")
        flag = flags.get(name, "--" + name.replace("_", "-"))
        help_text = docs.get(name, "").replace("``", "").replace("%", "%%")
        kw: dict[str, Any] = {"dest": _dest(cls, name), "default": default}
        tp = hints[name]
        if tp is bool and name not in types:
            kw["action"] = argparse.BooleanOptionalAction if default else "store_true"
        else:
            if name in types:
                kw["type"] = types[name]
            elif isinstance(tp, type) and issubclass(tp, enum.Enum):
                kw["choices"] = [m.value for m in tp]
                kw["default"] = to_dict(default)
            elif tp in (int, float, str):
                kw["type"] = tp
            else:
                raise TypeError(f"{cls.__name__}.{name}: no flag type for {tp!r}; pass types={{{name!r}: ...}}")
            kw["metavar"] = name.upper() if "choices" not in kw else None
            help_text = f"{help_text.removesuffix('.')} (default {to_dict(default)})".lstrip()
        parser.add_argument(flag, help=help_text, **kw)


def flag_values(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """The values of ``cls``'s flags that ``add_flags`` added, by field name (enum fields as members)."""
    hints, prefix = _hints(cls), _dest(cls, "")
    return {dest[len(prefix):]: _convert(hints[dest[len(prefix):]], value, dest[len(prefix):])
            for dest, value in vars(args).items() if dest.startswith(prefix)}
