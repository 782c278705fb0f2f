"""Flags generated from a settings dataclass (:mod:`activegeo.utils.config`).

One flag per field, named after it (``batch_size`` -> ``--batch-size``; a bool ``use_x``
-> ``--x/--no-x``, any other bool ``x`` -> ``--x/--no-x``); its help is the field's
docstring plus the default, read from the dataclass and the presets, never written by
hand.  Path fields (:data:`~activegeo.utils.config.INPUT` / ``OUTPUT``) are required
unless a preset fills them.  A flag the user did not give is absent from the parsed
namespace, so a preset's value stands unless the command line overrides it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from collections.abc import Callable, Iterable
from typing import Any

from activegeo.utils.config import field_docs, path_kind
from activegeo.utils.errors import UserError


def flag_name(f: dataclasses.Field, hint) -> str:
    name = f.name
    if hint is bool and name.startswith("use_"):
        name = name[len("use_"):]
    return "--" + name.replace("_", "-")


def _base(hint):
    """``X | None`` -> X (None is the default, never typed)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return hint


def key_value_pairs(pairs: list[str]) -> dict:
    """``["d=96", "path=/m"]`` -> ``{"d": 96, "path": "/m"}`` (JSON values where they parse)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UserError(f"expected KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _default_text(f: dataclasses.Field, presets: Iterable[Any]) -> str:
    default = f.default if f.default is not dataclasses.MISSING else (
        f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
    by_preset = {json.dumps(getattr(p, f.name), default=str) for p in presets}
    shown = "none" if default is None else json.dumps(default) if isinstance(default, str) else str(default)
    if by_preset - {json.dumps(default, default=str)}:
        return f"default {shown}; the preset may set it"
    return f"default {shown}"


def add_config_flags(parser: argparse.ArgumentParser, cls: type, presets: Iterable[Any] = (),
                     parsers: dict[str, Callable[[list[str]], Any]] | None = None,
                     metavars: dict[str, str] | None = None) -> None:
    """One flag per field of dataclass ``cls``.  ``presets``: instances whose values the help
    mentions; ``parsers``: field -> function of the repeated strings of a dict field (default
    :func:`key_value_pairs`)."""
    presets, parsers, metavars = list(presets), parsers or {}, metavars or {}
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(f"settings ({cls.__name__})")
    for f in dataclasses.fields(cls):
        hint = _base(hints[f.name])
        doc = docs.get(f.name, "")
        kw: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS}
        kind = path_kind(f)
        if kind is not None:
            filled = any(getattr(p, f.name) for p in presets)
            kw |= {"required": not filled and f.default in ("", dataclasses.MISSING), "metavar": "PATH",
                   "help": doc}
            if not kw["required"] and f.default not in ("", None):
                kw["help"] = f"{doc} ({_default_text(f, presets)})"
        elif hint is bool:
            kw |= {"action": argparse.BooleanOptionalAction, "help": f"{doc} ({_default_text(f, presets)})"}
        elif typing.get_origin(hint) is tuple or hint is tuple:
            args = typing.get_args(hint)
            kw |= {"nargs": len(args) if args and args[-1] is not Ellipsis else "+",
                   "type": _base(args[0]) if args else float, "help": f"{doc} ({_default_text(f, presets)})"}
        elif hint is dict or typing.get_origin(hint) is dict:
            kw |= {"action": "append", "metavar": metavars.get(f.name, "KEY=VALUE"),
                   "help": f"{doc} (repeatable)"}
        elif typing.get_origin(hint) is list:
            kw |= {"nargs": "+", "type": _base(typing.get_args(hint)[0]),
                   "help": f"{doc} ({_default_text(f, presets)})"}
        else:
            kw |= {"type": hint if hint in (int, float, str) else str,
                   "help": f"{doc} ({_default_text(f, presets)})"}
            if f.name in metavars:
                kw["metavar"] = metavars[f.name]
        group.add_argument(flag_name(f, hint), **kw)


def given_settings(args: argparse.Namespace, cls: type,
                   parsers: dict[str, Callable[[list[str]], Any]] | None = None) -> dict:
    """The fields of ``cls`` the command line gave, converted to the field types."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if not hasattr(args, f.name):
            continue
        value = getattr(args, f.name)
        hint = _base(hints[f.name])
        if hint is dict or typing.get_origin(hint) is dict:
            value = (parsers or {}).get(f.name, key_value_pairs)(value)
        elif typing.get_origin(hint) is tuple or hint is tuple:
            value = tuple(value)
        out[f.name] = value
    return out
