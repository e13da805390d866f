"""Build argparse parsers from frozen config dataclasses, so the CLI and the code read the same configs.

Supported field types: str, int, float, bool (as --flag / --no-flag), pathlib.Path, Literal[...] (choices),
`X | None` (optional), tuple[X, ...] (one or more values). Field names map to --kebab-case options; fields
without a default are required options.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add one option per field of dataclass `cls`; help text comes from the field's metadata["help"]."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, _ = _unwrap_optional(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = f.metadata.get("help", "")
        if has_default:
            help_text += f" (default: {default})"
        kwargs: dict[str, Any] = {"dest": f.name, "help": help_text}
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
            continue
        if get_origin(tp) is tuple:
            inner = get_args(tp)[0]
            kwargs.update(nargs="+", type=inner if inner in (int, float) else (Path if inner is Path else str))
        elif get_origin(tp) is Literal:
            kwargs.update(choices=list(get_args(tp)), type=type(get_args(tp)[0]))
        else:
            kwargs["type"] = tp
        kwargs["required"] = not has_default
        if has_default:
            kwargs["default"] = default
        parser.add_argument(flag, **kwargs)


def dataclass_from_args(cls: type, ns: argparse.Namespace) -> Any:
    """Instantiate `cls` from the parsed options (its __post_init__ validates them)."""
    values = {}
    for f in dataclasses.fields(cls):
        value = getattr(ns, f.name)
        if isinstance(value, list):
            value = tuple(value)
        values[f.name] = value
    return cls(**values)
