"""Checked frozen dataclasses: the machinery under :mod:`spslam.config`.

A field's type carries its valid values: ``Literal[...]`` lists the choices of a string field,
``Annotated[float, Range(...)]`` (or :class:`Pattern`) bounds a value. :func:`build` makes an
instance from nested plain data (a recipe) and checks every value, naming the key; a dataclass
that derives from :class:`Checked` is checked the same way when it is built in code.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass
from types import MappingProxyType
from typing import Annotated, Any, ClassVar, Literal, Mapping

_NONE: Mapping[str, str] = MappingProxyType({})


class ConfigError(ValueError):
    """A recipe or override names an unknown key or gives a value of the wrong type or range."""


@dataclass(frozen=True)
class Range:
    """The valid values of a numeric field: ``lo <= v`` (``lo < v`` when ``open_lo``), ``v <= hi``
    (None: unbounded), and none of ``exclude``."""

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    exclude: tuple = ()

    def allows(self, v: float) -> bool:
        if self.lo is not None and (v <= self.lo if self.open_lo else v < self.lo):
            return False
        return (self.hi is None or v <= self.hi) and v not in self.exclude

    def describe(self) -> str:
        """E.g. '> 0', '>= 0 and not 1', 'in [-1, 1]'."""
        if self.lo is not None and self.hi is not None:
            text = f"in [{self.lo:g}, {self.hi:g}]"
        elif self.lo is not None:
            text = f"{'>' if self.open_lo else '>='} {self.lo:g}"
        else:
            text = f"<= {self.hi:g}"
        return text + "".join(f" and not {x:g}" for x in self.exclude)


@dataclass(frozen=True)
class Pattern:
    """The valid values of a string field: a full match of ``regex``, described as ``text``."""

    regex: str
    text: str

    def allows(self, v: str) -> bool:
        return re.fullmatch(self.regex, v) is not None

    def describe(self) -> str:
        return f"one of {self.text}"


class Checked:
    """Base of the config dataclasses: one built directly (``VolumeConfig(...)``,
    ``dataclasses.replace``) is checked like one that :func:`from_dict` builds."""

    __dataclass_fields__: ClassVar[dict[str, Any]]  # set by @dataclass on each subclass

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                continue  # a section: checked when it was built
            checked = _coerce(value, hints[f.name], f"{type(self).__name__}.{f.name}")
            if checked is not value:
                object.__setattr__(self, f.name, checked)


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """The field types of a config dataclass (with their ``Annotated`` extras), computed once."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls, include_extras=True)
    return _HINTS[cls]


Pos = Annotated[float, Range(0.0, open_lo=True)]
NonNeg = Annotated[float, Range(0.0)]
Fraction = Annotated[float, Range(0.0, 1.0)]
PosInt = Annotated[int, Range(1)]
NonNegInt = Annotated[int, Range(0)]


def _coerce(value: Any, tp: Any, where: str, renamed: Mapping[str, str] = _NONE) -> Any:
    """``value`` checked against the field type ``tp`` (plain, ``Literal`` or ``Annotated`` with a
    :class:`Range`), ints widened to float where a float is expected; ConfigError otherwise."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in tp.__args__:
            allowed = ", ".join(str(a) for a in tp.__args__)
            raise ConfigError(f"{where}: must be one of {allowed}; got {value!r}")
        return value
    if origin is Annotated:
        value = _coerce(value, tp.__origin__, where, renamed)
        for rng in (m for m in tp.__metadata__ if isinstance(m, (Range, Pattern))):
            if not rng.allows(value):
                raise ConfigError(f"{where}: must be {rng.describe()}; got {value!r}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return build(tp, value, renamed, where)
    return _scalar(value, tp, where)


# the Python types a YAML value of a plain field's type may have (bool is never a number)
_SCALARS: dict[Any, tuple[type, ...]] = {float: (int, float), int: (int,), bool: (bool,),
                                         str: (str,)}


def _scalar(value: Any, tp: Any, where: str) -> Any:
    """``value`` as a plain field of type ``tp``, ints widened to float; ConfigError otherwise."""
    if not _is_scalar(value, tp):
        raise ConfigError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {value!r}")
    return float(value) if tp is float else value


def _is_scalar(value: object, tp: Any) -> bool:
    accepted = _SCALARS.get(tp, ())
    return isinstance(value, accepted) and (tp is bool or not isinstance(value, bool))


def build(cls: type, data: dict, renamed: Mapping[str, str] = _NONE, where: str = "") -> Any:
    """An instance of the config dataclass ``cls`` from nested plain data, every value checked;
    missing keys take the defaults. An unknown key is an error; one in ``renamed`` (old key ->
    new) names its new spelling."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        if key in renamed:
            raise ConfigError(f"config key '{key}' is now '{renamed[key]}'")
        raise ConfigError(f"unknown config key '{key}'")
    kwargs = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        if isinstance(value, dict):  # a partial section keeps this field's defaults for the rest
            value = {**_default_section(cls, name), **value}
        kwargs[name] = _coerce(value, hints[name], key, renamed)
    return cls(**kwargs)


def _default_section(cls: type, name: str) -> dict:
    """The default of a section field ``name`` of ``cls`` as plain data (``refine.lr`` is not
    ``LearningRates()``: its pose rate differs); {} for a field that is not a section."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default_factory is dataclasses.MISSING:
        return {}
    default = f.default_factory()
    return dataclasses.asdict(default) if isinstance(default, Checked) else {}
