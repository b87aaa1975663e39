"""Typed dataclass configs: YAML/JSON loading, dotted command-line overrides, strict validation.

Every experiment setting in dspv2 is a ``@dataclass``. This module turns nested plain data
(from YAML, JSON or ``a.b.c=value`` overrides) into those dataclasses and back, and refuses
anything it does not understand with a message that names the offending key and what was
expected there. Polymorphic fields (e.g. ``policy`` may be any registered policy config) are
resolved through :class:`ChoiceRegistry` and a ``type`` key, as in LeRobot/draccus.

Example::

    cfg = load_config(TrainConfig, "configs/train/small_cpu.yaml", ["policy.dim_model=256", "steps=50"])
"""

from __future__ import annotations

import dataclasses
import enum
import json
import re
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value, key or file is wrong. The message names where."""


class ChoiceRegistry:
    """Mixin for a config base class whose concrete subclass is chosen by a ``type`` string.

    Subclasses register with ``@Base.register("name")``; ``from_dict(Base, {"type": "name", ...})``
    builds the registered subclass. ``to_dict`` writes the ``type`` key back.
    """

    _choices: ClassVar[dict[str, type]]
    type_name: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if ChoiceRegistry in cls.__bases__:
            cls._choices = {}

    @classmethod
    def register(cls, name: str):
        def wrap(sub: type[T]) -> type[T]:
            if name in cls._choices and cls._choices[name] is not sub:
                raise ConfigError(f"{cls.__name__}: type {name!r} registered twice")
            cls._choices[name] = sub
            sub.type_name = name
            return sub

        return wrap

    @classmethod
    def choices(cls) -> dict[str, type]:
        return dict(cls._choices)

    @classmethod
    def choice(cls, name: str) -> type:
        if name not in cls._choices:
            raise ConfigError(f"unknown {cls.__name__} type {name!r}; registered: {sorted(cls._choices)}")
        return cls._choices[name]


# numbers as people type them, e.g. 1e-3, 5E4, -2.5e+1 (YAML 1.1 only reads 1.0e-3 as a float)
_NUMBER_RE = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def _is_registry_base(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, ChoiceRegistry) and ChoiceRegistry in tp.__bases__


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Convert plain data ``value`` to type ``tp``, or raise ConfigError naming ``where``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        args = get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{where}: may not be null (expected {_type_name(tp)})")
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)} ({'; '.join(errors)})")
    if origin is typing.Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {list(allowed)}")
        return value
    if value is None:
        raise ConfigError(f"{where}: may not be null (expected {_type_name(tp)})")
    if origin in (list, Sequence):
        (item_tp,) = get_args(tp) or (Any,)
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_convert(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple:
        args = get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(f"{where}: expected a list/tuple, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping):
        key_tp, val_tp = get_args(tp) or (Any, Any)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return {_convert(k, key_tp, where): _convert(v, val_tp, f"{where}.{k}") for k, v in value.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, str) and hasattr(tp, "from_config_str"):
            try:
                return tp.from_config_str(value)
            except (KeyError, ValueError) as err:
                raise ConfigError(f"{where}: {err}") from None
        if isinstance(value, str) and _is_registry_base(tp):  # `policy: dspv2` = `policy: {type: dspv2}`
            return from_dict(tp, {"type": value}, where)
        return from_dict(tp, value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{where}: {value!r} is not one of {[e.value for e in tp]}") from None
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _NUMBER_RE.match(value.strip()):
            return float(value)  # YAML 1.1 reads 1e-3 (no dot) as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def from_dict(cls: type[T], data: Mapping[str, Any] | None, where: str | None = None) -> T:
    """Build dataclass ``cls`` from nested plain data; unknown keys and wrong types are errors."""
    where = where or cls.__name__
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(
            f"{where}: expected a mapping of {cls.__name__} fields, got {data!r}"
            + (
                f" (known fields: {sorted(f.name for f in dataclasses.fields(cls) if f.init)})"
                if dataclasses.is_dataclass(cls)
                else ""
            )
        )
    data = dict(data or {})
    if _is_registry_base(cls) or (
        isinstance(cls, type) and issubclass(cls, ChoiceRegistry) and "type" in data
    ):
        type_value = data.pop("type", None) or getattr(cls, "type_name", "")
        if not type_value:
            raise ConfigError(f"{where}: missing 'type' (one of {sorted(cls.choices())})")
        try:
            sub = cls.choice(type_value)
        except ConfigError as err:
            raise ConfigError(f"{where}.type: {err}") from None
        if not issubclass(sub, cls):
            raise ConfigError(f"{where}: type {type_value!r} is not a {cls.__name__}")
        cls = sub
    elif not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown config field(s) {unknown}; known fields: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        if isinstance(value, Mapping):
            value = _over_default(fields[name], value)
        kwargs[name] = _convert(value, hints[name], f"{where}.{name}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{where}: {err}") from err


def _over_default(f: dataclasses.Field, value: Mapping[str, Any]) -> Mapping[str, Any]:
    """A partial mapping for a field whose default is a dataclass refines that default.

    So ``optimizer: {lr: 1e-3}`` keeps the method's other optimizer defaults instead of falling back
    to the optimizer class's generic ones. A registry field given another ``type`` starts afresh.
    """
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    elif f.default is not dataclasses.MISSING:
        default = f.default
    else:
        return value
    if not (dataclasses.is_dataclass(default) and not isinstance(default, type)):
        return value
    base = to_dict(default)
    if "type" in value and base.get("type") != value["type"]:
        return value
    return merge(base, value)


def to_dict(obj: Any) -> Any:
    """Plain-data (JSON/YAML-safe) form of a config; registry subclasses carry their ``type``."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        if isinstance(obj, ChoiceRegistry):
            out["type"] = obj.type_name
        for f in dataclasses.fields(obj):
            if f.init:
                out[f.name] = to_dict(getattr(obj, f.name))
        return out
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def load_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON mapping, with the file named in any error."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (yaml.YAMLError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: cannot parse: {err}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def parse_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """Turn ``["a.b=3", "--c=[1, 2]", "d=null"]`` into a nested dict; values are parsed as YAML."""
    nested: dict[str, Any] = {}
    for item in overrides:
        text = item[2:] if item.startswith("--") else item
        if "=" not in text:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        key, raw = text.split("=", 1)
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(f"override {item!r}: empty key component")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            value = raw
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part!r} is already set to a value")
        node[parts[-1]] = value
    return nested


def merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``update`` wins. Changing a registry ``type`` drops the old subtree."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            old = out[key]
            if "type" in value and "type" in old and value["type"] != old["type"]:
                out[key] = dict(value)
            else:
                out[key] = merge(old, value)
        else:
            out[key] = value
    return out


def load_config(
    cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = (), base: Any = None
) -> T:
    """Defaults (or ``base``) ← file ← overrides, validated into ``cls``."""
    data: dict[str, Any] = to_dict(base) if base is not None else {}
    if path is not None:
        data = merge(data, load_file(path))
    if overrides:
        data = merge(data, parse_overrides(overrides))
    return from_dict(cls, data)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write a config as YAML (``.yaml``/``.yml``) or JSON, atomically."""
    path = Path(path)
    data = to_dict(cfg)
    text = json.dumps(data, indent=2) if path.suffix == ".json" else yaml.safe_dump(data, sort_keys=False)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def replace(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` that re-runs validation."""
    return dataclasses.replace(cfg, **changes)
