"""Typed, validated settings: one source of defaults for the library, the YAML files and the CLI.

Every configuration class (:mod:`nvsm.configs`: :class:`~nvsm.configs.train.TrainConfig`,
:class:`~nvsm.configs.nvsm.NVSMConfig`, :class:`~nvsm.configs.pose.PoseConfig`, ...) declares its
fields with :func:`setting`: the default, a help text, a *section* and the allowed range or
choices. :func:`validate` (called when an object is built) checks every field's type and range and
raises a ``ValueError`` that names the field, so ``TrainConfig(lr="fast")`` fails at once::

    ValueError: TrainConfig.lr: expected a number, got 'fast'

The sections group the flat fields of :class:`~nvsm.configs.train.TrainConfig` the way a run file
(:class:`nvsm.config.RunConfig`) and ``nvsm train --help`` show them (``data``, ``model``,
``optimisation``). This module imports nothing of nvsm, so every configuration class can use it.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import MISSING, field, fields
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "add_arguments",
    "add_override_arguments",
    "default_of",
    "defaults_of",
    "given_options",
    "merge",
    "override_values",
    "read_yaml",
    "section_fields",
    "setting",
    "validate",
]


def setting(
    default: Any = MISSING,
    help: str = "",
    *,
    section: str = "",
    choices: tuple | None = None,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    cli: bool = True,
    flag: str | None = None,
    metavar: str | tuple[str, ...] | None = None,
    default_factory: Any = MISSING,
) -> Any:
    """A dataclass field with its help text, section and allowed values (checked by :func:`validate`).

    Args:
        default: the default (none: the field is required).
        help: one line for ``--help`` and the docs.
        section: the group the field belongs to in run files and ``--help``.
        choices: the allowed values (of each element, for tuples).
        low, high: the allowed range of a number (of each element, for tuples), inclusive unless
            ``low_open``.
        cli: whether ``nvsm train`` has an option for it.
        flag: that option's name (default ``--<name with dashes>``).
        metavar: how ``--help`` names the option's value (a tuple: one name per element of a
            fixed-length tuple field).
    """
    meta = {
        "help": help,
        "section": section,
        "choices": choices,
        "low": low,
        "high": high,
        "low_open": low_open,
        "cli": cli,
        "flag": flag,
        "metavar": metavar,
    }
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def _describe(tp: Any) -> str:
    return {int: "a whole number", float: "a number", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _check_value(where: str, value: Any, tp: Any, meta: dict[str, Any]) -> Any:
    """``value`` checked against the type ``tp`` and ``meta``'s range/choices; tuples come back as tuples."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _check_value(where, value, inner[0], meta)
        errors = []
        for a in inner:
            try:
                return _check_value(where, value, a, meta)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0])
    if origin is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_check_value(f"{where}[{i}]", v, elem, meta) for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected a whole number, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
    elif isinstance(tp, type) and not isinstance(value, tp):
        raise ValueError(f"{where}: expected {_describe(tp)}, got {value!r}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ValueError(f"{where}: must be one of {list(meta['choices'])}, got {value!r}")
    low, high = meta.get("low"), meta.get("high")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if value != value or value in (float("inf"), float("-inf")):  # NaN, infinities
            raise ValueError(f"{where}: must be a finite number, got {value!r}")
        if low is not None and (value < low or (meta.get("low_open") and value == low)):
            raise ValueError(f"{where}: must be {'>' if meta.get('low_open') else '>='} {low}, got {value!r}")
        if high is not None and value > high:
            raise ValueError(f"{where}: must be <= {high}, got {value!r}")
    return value


def validate(obj: Any) -> None:
    """Check every field of the dataclass ``obj`` against its type and its :func:`setting` range or
    choices; lists given for tuple fields become tuples (in place).

    Raises:
        ValueError: ``"<Class>.<field>: ..."`` for the first field that is wrong.
    """
    cls = type(obj)
    hints = typing.get_type_hints(cls)
    for f in fields(obj):
        where = f"{cls.__name__}.{f.name}"
        value = _check_value(where, getattr(obj, f.name), hints.get(f.name, Any), dict(f.metadata))
        if value is not getattr(obj, f.name):
            object.__setattr__(obj, f.name, value)


def section_fields(cls: type) -> dict[str, list[dataclasses.Field]]:
    """The fields of the configuration class ``cls`` by section (in declaration order; fields without
    a section, such as :attr:`nvsm.train.TrainConfig.method`, are left out)."""
    out: dict[str, list[dataclasses.Field]] = {}
    for f in fields(cls):
        if f.metadata.get("section"):
            out.setdefault(f.metadata["section"], []).append(f)
    return out


def default_of(f: dataclasses.Field) -> Any:
    """A field's default (``MISSING`` when it is required)."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return MISSING


def defaults_of(cls: type) -> dict[str, Any]:
    """``{name: default}`` of the configuration class ``cls``'s fields that have one."""
    return {f.name: d for f in fields(cls) if (d := default_of(f)) is not MISSING}


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from ``path`` (``{}`` for an empty file).

    Raises:
        ValueError: unreadable, not YAML, or not a mapping (naming the file).
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping of sections, got {type(raw).__name__}")
    return raw


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base`` section by section (mappings merge, anything else replaces)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# ------------------------------------------------------------------------------ command-line options


def _fmt_default(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return " ".join(str(v) for v in value)
    return str(value)


def _parser(where: str, tp: Any, meta: dict[str, Any]):
    """An argparse ``type`` for one value of type ``tp`` (an element's type for tuples), checked
    with :func:`validate`'s rules."""
    import argparse

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    optional = origin in (typing.Union, types.UnionType) and type(None) in args
    base = next((a for a in args if a is not type(None)), tp) if optional else tp

    def parse(text: str) -> Any:
        if optional and text.lower() in ("none", "all"):
            return None
        try:
            value = {int: int, float: float}.get(base, str)(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {_describe(base)}, got {text!r}") from None
        try:
            return _check_value(where, value, base, meta)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None

    return parse


def add_arguments(parser: Any, cls: type, titles: dict[str, str] | None = None) -> None:
    """Add an option for every field of the configuration class ``cls`` that has a section and
    ``cli`` (:func:`setting`) to the argparse ``parser``, one argument group per section, with the
    field's help text and default (the class's: one source of defaults). Options given land in the
    namespace as ``cfg:<section>:<field>``; options not given are absent (see :func:`given_options`).
    """
    import argparse

    hints = typing.get_type_hints(cls)
    for sec, fs in section_fields(cls).items():
        group = parser.add_argument_group(sec, (titles or {}).get(sec))
        for f in fs:
            meta = dict(f.metadata)
            if not meta.get("cli", True):
                continue
            flag = meta.get("flag") or "--" + f.name.replace("_", "-")
            default = default_of(f)
            help_text = meta.get("help", "")
            help_text += (
                " (required unless in --config)" if default is MISSING else f" (default: {_fmt_default(default)})"
            )
            help_text = help_text.replace("%", "%%")
            dest = f"cfg:{sec}:{f.name}"
            tp = hints.get(f.name, Any)
            kw: dict[str, Any] = {"dest": dest, "default": argparse.SUPPRESS, "help": help_text}
            if tp is bool:
                group.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
            elif typing.get_origin(tp) is tuple:
                elem = (typing.get_args(tp) or (str,))[0]
                group.add_argument(
                    flag, nargs="+", type=_parser(f"{cls.__name__}.{f.name}", elem, meta), metavar=f.name.upper(), **kw
                )
            else:
                metavar = "{" + ",".join(map(str, meta["choices"])) + "}" if meta.get("choices") else f.name.upper()
                group.add_argument(flag, type=_parser(f"{cls.__name__}.{f.name}", tp, meta), metavar=metavar, **kw)


def add_override_arguments(parser: Any, cls: type, names: tuple[str, ...]) -> None:
    """Add to the argparse ``parser`` (in this order) an option for each field ``names`` of the
    configuration class ``cls`` that overrides it when given (:func:`add_arguments` is for whole
    configurations): the field's ``flag`` (default ``--<name with dashes>``), help text (where
    ``{default}`` stands for the class's default: one source of defaults) and ``metavar`` (default: its
    choices, ``{a,b}``, or argparse's); values are
    checked as :func:`validate` checks the field. A ``bool`` field that defaults to off is a switch
    (``store_true``); a tuple field takes its elements (as many as a fixed-length tuple has, else one
    or more); any other option is ``None`` when not given. The namespace's name of each option is
    argparse's own (from the flag: ``--front-back`` -> ``front_back``); :func:`override_values`
    collects those given.

    Raises:
        ValueError: a name that is no field of ``cls``, or a ``bool`` field that defaults to on.
    """
    hints = typing.get_type_hints(cls)
    by_name = {f.name: f for f in fields(cls)}
    for name in names:
        if name not in by_name:
            raise ValueError(f"{cls.__name__} has no setting {name!r}")
        f = by_name[name]
        meta = dict(f.metadata)
        flag = _override_flag(f)
        help_text = meta.get("help", "").replace("{default}", _fmt_default(default_of(f))).replace("%", "%%")
        tp = hints.get(name, Any)
        kw: dict[str, Any] = {"help": help_text or None}
        if meta.get("metavar") is not None:
            kw["metavar"] = meta["metavar"]
        elif meta.get("choices"):
            kw["metavar"] = "{" + ",".join(map(str, meta["choices"])) + "}"
        if tp is bool:
            if default_of(f) is not False:
                raise ValueError(f"{cls.__name__}.{name}: a switch that overrides must default to off")
            parser.add_argument(flag, action="store_true", **kw)
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            fixed = bool(args) and Ellipsis not in args
            elem = args[0] if args else str
            kw["nargs"] = len(args) if fixed else "+"
            parser.add_argument(flag, type=_parser(f"{cls.__name__}.{name}", elem, meta), default=None, **kw)
        else:
            parser.add_argument(flag, type=_parser(f"{cls.__name__}.{name}", tp, meta), default=None, **kw)


def _override_flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def override_values(namespace: Any, cls: type, names: tuple[str, ...]) -> dict[str, Any]:
    """``{field: value}`` of the options :func:`add_override_arguments` added for ``names`` that
    were given (a switch: when on; a tuple field's elements as a tuple), to build ``cls`` with:
    the settings not given keep the class's defaults."""
    by_name = {f.name: f for f in fields(cls)}
    out: dict[str, Any] = {}
    for name in names:
        value = getattr(namespace, _override_flag(by_name[name]).lstrip("-").replace("-", "_"))
        if value is not None and value is not False:
            out[name] = tuple(value) if isinstance(value, list) else value
    return out


def given_options(namespace: Any) -> dict[str, dict[str, Any]]:
    """The options :func:`add_arguments` added that were given, nested by section:
    ``{"optimisation": {"lr": 0.001}, ...}``."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in vars(namespace).items():
        if key.startswith("cfg:"):
            _, sec, name = key.split(":", 2)
            out.setdefault(sec, {})[name] = list(value) if isinstance(value, list) else value
    return out
