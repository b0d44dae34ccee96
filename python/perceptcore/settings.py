"""Typed settings. A command's settings are a dataclass whose fields carry their help text
(:func:`setting`); the command line's arguments, defaults and help are derived from it
(:func:`add_arguments`, :func:`from_args`), and it goes to JSON and back with validation
(:func:`to_dict`, :func:`from_dict`): a run folder's ``config.json``, a model file's configs and a
tracking folder's ``summary.json`` are read this way. A settings class checks its values in
``__post_init__`` and raises :class:`SettingError`, which names the offending parameter; the
command line shows that parameter as its flag.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

T = typing.TypeVar("T")
_PARAMETER = re.compile(r"`(\w+)`")


class SettingError(ValueError):
    """A parameter out of range. The message marks each parameter it names in backticks,
    ```size` must be in [8, 1024]``; ``str()`` reads ``size must be in [8, 1024]`` and
    :meth:`with_flags` ``--size must be in [8, 1024]``.

    Example:
        >>> err = SettingError("`max_lag` must be in (0, 5], got 9")
        >>> str(err)
        'max_lag must be in (0, 5], got 9'
        >>> err.with_flags({"max_lag": "--max-lag"})
        '--max-lag must be in (0, 5], got 9'
    """

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return _PARAMETER.sub(r"\1", self.message)

    def with_flags(self, flags: dict[str, str]) -> str:
        """The message with each parameter that ``flags`` knows as its command-line flag."""
        return _PARAMETER.sub(lambda m: flags.get(m.group(1), m.group(1)), self.message)


def setting(
    default: Any = dataclasses.MISSING,
    help: str = "",
    *,
    flag: str | None = None,
    short: str | None = None,
    choices: Sequence[str] | None = None,
    parse: Callable[[str], Any] | None = None,
    metavar: str | None = None,
    exclusive: str | None = None,
    repeat: bool = False,
    cli: bool = True,
) -> Any:
    """A dataclass field with what its command-line flag needs. ``flag`` defaults to the field's
    name as ``--kebab-case``; ``parse`` turns the text into the value (default: the field's type);
    fields sharing an ``exclusive`` group name are mutually exclusive; ``repeat``: the flag may be
    given several times, each value an item of a list field or a (key, value) pair of a dict
    field; ``cli=False``: not on the command line (set by the program)."""
    metadata = {
        "help": help,
        "flag": flag,
        "short": short,
        "choices": tuple(choices) if choices is not None else None,
        "parse": parse,
        "metavar": metavar,
        "exclusive": exclusive,
        "repeat": repeat,
        "cli": cli,
    }
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def flag_of(cls: type, name: str) -> str:
    """The command-line flag of field ``name`` of ``cls``."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return field.metadata.get("flag") or "--" + name.replace("_", "-")


def _default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def _optional(tp: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) < len(typing.get_args(tp))
    return tp, False


def _help(field: dataclasses.Field, base: Any) -> str:
    text = field.metadata.get("help", "")
    default = _default(field)
    shown = not (default is None or default is dataclasses.MISSING or base is bool or default in ([], {}))
    if not shown or "default" in text:
        return text
    if isinstance(default, tuple):
        default = ",".join(map(str, default))
    elif isinstance(default, float):
        default = f"{default:g}"
    return f"{text} (default {default})" if text else f"default {default}"


def add_arguments(parser: argparse.ArgumentParser, cls: type, *, skip: Sequence[str] = ()) -> None:
    """Adds a flag to ``parser`` for each command-line field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    groups: dict[str, Any] = {}
    # A class's own fields first, then those it shares with others (keyword-only, from a base).
    for field in sorted(dataclasses.fields(cls), key=lambda f: bool(f.kw_only)):
        meta = field.metadata
        if not meta.get("cli", True) or field.name in skip:
            continue
        base, _ = _optional(hints[field.name])
        names = [flag_of(cls, field.name)] + ([meta["short"]] if meta.get("short") else [])
        default = _default(field)
        kwargs: dict[str, Any] = {"dest": field.name, "help": _help(field, base)}
        if base is bool:
            kwargs.update(action=argparse.BooleanOptionalAction if default else "store_true", default=default)
        else:
            repeated_item = meta.get("repeat") and typing.get_origin(base) is list
            parse = meta.get("parse")
            kwargs["type"] = _flag_parse(parse) if parse else (typing.get_args(base)[0] if repeated_item else base)
            if meta.get("repeat"):
                kwargs["action"] = "append"
            if meta.get("choices"):
                kwargs["choices"] = meta["choices"]
            if meta.get("metavar"):
                kwargs["metavar"] = meta["metavar"]
            if default is dataclasses.MISSING:
                kwargs["required"] = True
            else:
                kwargs["default"] = None if meta.get("repeat") else default
        target = parser
        if meta.get("exclusive"):
            if meta["exclusive"] not in groups:
                groups[meta["exclusive"]] = parser.add_mutually_exclusive_group()
            target = groups[meta["exclusive"]]
        target.add_argument(*names, **kwargs)


def _flag_parse(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` with a SettingError read as argparse's, its message shown (argparse would
    replace it with "invalid parse value")."""

    def checked(text: str) -> Any:
        try:
            return parse(text)
        except SettingError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return checked


def from_args(cls: type[T], args: argparse.Namespace, **values: Any) -> T:
    """An instance of ``cls`` from the parsed flags that :func:`add_arguments` made (and ``values``
    for the fields the command sets itself); its ``__post_init__`` validates it."""
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if field.name in values or not hasattr(args, field.name):
            continue
        value = getattr(args, field.name)
        if field.metadata.get("repeat") and value is None:
            value = _default(field)
        elif field.metadata.get("repeat") and typing.get_origin(_optional(hints[field.name])[0]) is dict:
            pairs = value
            value = {}
            for key, item in pairs:
                if key in value:
                    raise ValueError(f"{flag_of(cls, field.name)} gives {key} twice")
                value[key] = item
        values[field.name] = value
    return cls(**values)


def to_dict(settings: Any) -> dict:
    """The settings as plain JSON values (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(settings)))


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """An instance of ``cls`` from :func:`to_dict`'s output, each value checked against its
    field's type; ``where`` names the source in errors (a file and a key). Fields missing from
    ``data`` take their defaults (files written before the field existed); an unknown key is an
    error."""
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where} has unknown setting{'s' * (len(unknown) > 1)} {', '.join(unknown)}")
    missing = sorted(n for n, f in fields.items() if n not in data and _default(f) is dataclasses.MISSING)
    if missing:
        raise ValueError(f"{where} lacks {', '.join(missing)}")
    hints = typing.get_type_hints(cls)
    values = {name: _coerce(hints[name], value, _key(where, name)) for name, value in data.items()}
    try:
        return cls(**values)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{where}: {err}") from None


def _key(where: str, name: str) -> str:
    """``file: a.b`` for key b of a in file."""
    return f"{where}.{name}" if ": " in where else f"{where}: {name}"


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` (from JSON) as type ``tp``, or a ValueError naming ``where``."""
    base, nullable = _optional(tp)
    if value is None:
        if nullable or base is Any:
            return None
        raise ValueError(f"{where} must not be null")
    origin, args = typing.get_origin(base), typing.get_args(base)
    if base is Any:
        return value
    if dataclasses.is_dataclass(base):
        return from_dict(base, value, where)
    if origin in (types.UnionType, typing.Union):  # one of several dataclasses: the first that reads it
        errors = []
        for option in args:
            try:
                return _coerce(option, value, where)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError(errors[-1])
    if base is bool:
        if isinstance(value, bool):
            return value
    elif base is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif base is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif base is str:
        if isinstance(value, str):
            return value
    elif origin is tuple and isinstance(value, list | tuple):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) == len(args):
            return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        raise ValueError(f"{where} must have {len(args)} values, got {len(value)}")
    elif origin is list and isinstance(value, list | tuple):
        return [_coerce(args[0] if args else Any, v, f"{where}[{i}]") for i, v in enumerate(value)]
    elif (origin is dict or base is dict) and isinstance(value, dict):
        return {k: _coerce(args[1], v, _key(where, k)) if args else v for k, v in value.items()}
    name = getattr(base, "__name__", str(base))
    raise ValueError(f"{where} must be {name}, got {json.dumps(value)[:60]}")


# Parsers of flag values (``setting(parse=...)``); their errors read as argparse's.


def names(text: str) -> list[str]:
    """``a,b,c`` -> ["a", "b", "c"]."""
    values = [s.strip() for s in text.split(",") if s.strip()]
    if not values:
        raise argparse.ArgumentTypeError(f"{text!r} names nothing")
    return values


def widths(text: str) -> tuple[int, ...]:
    """``64,128`` -> (64, 128), each a positive integer."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: widths must be positive integers")
    return values


ImageSize = tuple[int, int]  # (height, width) in pixels
STORE_SIDES = (8, 1024)  # the sides a store's images may have
BATCH_DEVICE = "auto"  # training, evaluation and prediction run batches, which a GPU speeds up
FRAME_DEVICE = "cpu"  # tracking, calibration and the viewer run a frame at a time, small work for a GPU
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def device_setting(default: str) -> Any:
    """The ``device`` field of a command: ``auto`` (CUDA when present), ``cpu``, ``cuda``, ``cuda:N``."""
    return setting(default, "auto (CUDA when present), cpu, cuda, cuda:1 ...")


def check_device(name: str) -> None:
    """A SettingError unless ``name`` is a device :func:`device_setting` allows."""
    if not (isinstance(name, str) and _DEVICE.fullmatch(name)):
        raise SettingError(
            f"`device` {name!r} is not a device; use auto, cpu, cuda or cuda:N (perceptcore runs on cpu or cuda)"
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnDevice:
    """The settings of a command that runs a frame at a time: its ``device`` (default cpu)."""

    device: str = device_setting(FRAME_DEVICE)

    def __post_init__(self) -> None:
        check_device(self.device)


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnBatchDevice(OnDevice):
    """The settings of a command that runs batches: its ``device`` (default auto)."""

    device: str = device_setting(BATCH_DEVICE)


def camera_setting() -> Any:
    """The ``camera`` field of a trainer: which of a store's cameras it learns."""
    return setting(None, "the store's camera whose frames it learns (default: the store's first)")


def check_distinct(settings: Any, name: str, key: Callable[[str], str] | None = None) -> None:
    """Sets field ``name`` to a list (a single value given becomes a list of it); a SettingError
    unless it holds one or more values, no two alike (compared by ``key``)."""
    value = getattr(settings, name)
    values = [value] if isinstance(value, str) else list(value)
    keys = [key(v) for v in values] if key else values
    if not values or len(set(keys)) != len(keys):
        raise SettingError(f"`{name}` must name one or several different ones, got {values}")
    object.__setattr__(settings, name, values)


def seed_setting(what: str) -> Any:
    """The ``seed`` field of a command, of ``what`` it draws."""
    return setting(0, f"seed of {what}")


def check_positive(settings: Any, *names: str, low: float = 0.0, inclusive: bool = False) -> None:
    """A SettingError for the first field of ``names`` that is not a finite number above ``low``
    (or at it, with ``inclusive``); a field that is None is left alone."""
    for name in names:
        value = getattr(settings, name)
        if value is None:
            continue
        inside = math.isfinite(value) and (value >= low if inclusive else value > low)
        if not inside:
            raise SettingError(f"`{name}` must be a finite number {'>=' if inclusive else '>'} {low:g}, got {value}")


def check_at_least(settings: Any, low: int, *names: str) -> None:
    """A SettingError for the first field of ``names`` below ``low``."""
    for name in names:
        if getattr(settings, name) < low:
            raise SettingError(f"`{name}` must be >= {low}, got {getattr(settings, name)}")


def check_within(settings: Any, name: str, low: float, high: float) -> None:
    """A SettingError unless field ``name`` lies in [low, high]."""
    value = getattr(settings, name)
    if not low <= value <= high:
        raise SettingError(f"`{name}` must be in [{low:g}, {high:g}], got {value}")


def as_image_size(value: Any, what: str = "image size", sides: tuple[int, int] = (1, 1 << 16)) -> ImageSize:
    """(height, width) from an int (a square side, as files written before non-square images
    hold it) or a (height, width) pair, each side within ``sides``."""
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        value = (int(value), int(value))
    try:
        H, W = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a side or (height, width), got {value!r}") from None
    low, high = sides
    if not (low <= H <= high and low <= W <= high):
        raise ValueError(f"{what} must have sides in [{low}, {high}], got {W}x{H} (width x height)")
    return H, W


def size_text(size: ImageSize) -> str:
    """``64px`` for a square (height, width), ``80x60`` (width x height, as cameras say) otherwise."""
    H, W = size
    return f"{W}px" if H == W else f"{W}x{H}"


def image_size(text: str) -> ImageSize:
    """``64`` (a square) or ``80x60`` (width x height) -> (height, width); the command checks
    the sides' range."""
    width, sep, height = text.lower().partition("x")
    try:
        return (int(height), int(width)) if sep else (int(width), int(width))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an image size: a side (64) or width x height (80x60)"
        ) from None


def numbers(unit: str) -> Callable[[str], tuple[float, ...]]:
    """A parser of a comma-separated list of finite numbers of ``unit``: ``10,20`` -> (10.0, 20.0)."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {unit}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: values must be finite numbers of {unit}")
        return values

    return parse


def positive(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number > 0")
    return value


def point(text: str) -> tuple[float, float, float]:
    """``x,y,z`` -> three finite floats."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r} is not three finite numbers x,y,z")
    return values


def named_path(text: str) -> tuple[str, str]:
    """``NAME=PATH`` -> (NAME, PATH), both non-empty."""
    name, _, path = text.partition("=")
    if not (name.strip() and path.strip()):
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=PATH")
    return name.strip(), path.strip()


def joint_range(text: str) -> tuple[str, tuple[float, float]]:
    """``NAME=LO:HI`` -> (NAME, (LO, HI)) with finite LO < HI."""
    name, _, bounds = text.partition("=")
    lo, _, hi = bounds.partition(":")
    try:
        low, high = float(lo), float(hi)
    except ValueError:
        low = high = math.nan
    if not (name.strip() and math.isfinite(low) and math.isfinite(high) and low < high):
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=LO:HI with finite LO < HI")
    return name.strip(), (low, high)


MEMORY_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
AUTO_MEMORY_SHARE = 0.5  # of MemAvailable, for a memory size of auto


def memory_bytes(text: str) -> int:
    """``frame_memory``'s bytes: a size (``512M``, ``2G``, ``1.5T``, bytes without a unit) or
    ``auto`` (half of the system's MemAvailable; all of it unknown: no limit)."""
    if text == "auto":
        available = _available_memory()
        return int(AUTO_MEMORY_SHARE * available) if available is not None else 1 << 62
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)B?\s*", text.upper())
    if match is None:
        raise SettingError(f"`frame_memory` must be auto or a size such as 512M or 2G, got {text!r}")
    return int(float(match.group(1)) * MEMORY_UNITS[match.group(2)])


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
