"""Command-line options derived from the parameter models (``engine.params``, and the API's job models):
one option per field, with its type, choices, bounds, default and description, so the CLI, the engine
and the API cannot drift apart."""

from __future__ import annotations

import argparse
import types
import typing
from typing import Annotated, Any, Literal

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined


def _strip(annotation: Any) -> tuple[Any, ...]:
    """The members of a (possibly optional, annotated) type, None and Annotated metadata dropped."""
    if typing.get_origin(annotation) is Annotated:
        return _strip(typing.get_args(annotation)[0])
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return tuple(m for a in typing.get_args(annotation) for m in _strip(a) if m is not type(None))
    return (annotation,)


def _literals(members: tuple[Any, ...]) -> list[Any]:
    return [v for m in members if typing.get_origin(m) is Literal for v in typing.get_args(m)]


def _number_or_word(words: list[Any], kind: type):
    def parse(text: str):
        if text in words:
            return text
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {' or '.join(words)} or a number, got {text!r}"
            ) from None

    parse.__name__ = f"{'/'.join(words)}-or-{kind.__name__}"
    return parse


def pairs(text: str) -> tuple[tuple[float, float], ...]:
    """ "az,el;az,el" -> ((az, el), ...)."""
    try:
        pairs = tuple(tuple(float(x) for x in item.split(",")) for item in text.split(";") if item.strip())
    except ValueError:
        pairs = ()
    if not pairs or any(len(p) != 2 for p in pairs):
        raise argparse.ArgumentTypeError(f"expected 'azimuth,elevation;...' like '0,0;90,30', got {text!r}")
    return pairs  # type: ignore[return-value]


def _words(choices: list[Any]):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t.strip() for t in text.split(",") if t.strip())
        bad = [t for t in items if t not in choices]
        if not items or bad or len(set(items)) != len(items):
            raise argparse.ArgumentTypeError(
                f"expected distinct comma-separated values of {','.join(choices)}, got {text!r}"
            )
        return items

    return parse


def names_or_indices(text: str) -> tuple[str | int, ...]:
    """ "body,2,glass" -> ("body", 2, "glass"): a ``materials`` selection (digits are indices)."""
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise argparse.ArgumentTypeError(f"expected NAME[,NAME...] (names or indices), got {text!r}")
    return tuple(int(t) if t.isdigit() else t for t in items)


# options named other than their field, and their metavars
FLAGS = {"variants": "--variant", "references": "--reference"}
METAVARS = {"variants": "NAME=PROMPT", "materials": "NAME[,NAME...]", "references": "[LOOK:]VIEW=IMAGE"}


def _help(field: FieldInfo) -> str:
    text = field.description or ""
    if field.default not in (None, PydanticUndefined, ""):
        shown = ",".join(field.default) if isinstance(field.default, tuple) else field.default
        text += f" (default: {shown})"
    return text.replace("%", "%%")


def add_param_options(
    parser: argparse.ArgumentParser,
    model: type[BaseModel],
    *,
    skip: tuple[str, ...] = (),
    flags: dict[str, str] | None = None,
) -> None:
    """An option for each field of ``model`` (``--steps``, ``--no-invert``, ...); an option left out
    leaves the model's own default. ``flags`` renames options (``{"prompts": "--prompt"}``)."""
    for name, field in model.model_fields.items():
        if name in skip:
            continue
        flag = {**FLAGS, **(flags or {})}.get(name, "--" + name.replace("_", "-"))
        kw: dict[str, Any] = {"dest": name, "default": None, "help": _help(field)}
        if name in METAVARS:
            kw["metavar"] = METAVARS[name]
        members = _strip(field.annotation)
        literals = _literals(members)
        others = [m for m in members if typing.get_origin(m) is not Literal]
        if members == (bool,):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
            continue
        if typing.get_origin(members[0]) is tuple:
            item = _strip(typing.get_args(members[0])[0])
            if typing.get_origin(item[0]) is tuple:
                kw["type"] = pairs
            elif _literals(item):
                kw["type"] = _words(_literals(item))
            elif set(item) == {str, int}:
                kw["type"] = names_or_indices
            else:  # one value a use: --prompt a --prompt b
                kw["action"] = "append"
        elif literals and others:
            kw["type"] = _number_or_word(literals, others[0])
        elif literals:
            kw["choices"] = literals
            kw["type"] = type(literals[0])
        else:
            kw["type"] = members[0]
        if field.is_required():
            kw["required"] = True
        parser.add_argument(flag, **kw)


def param_values(args: argparse.Namespace, model: type[BaseModel], *, skip: tuple[str, ...] = ()) -> dict:
    """The options of ``model``'s fields that were given, for ``model(**values)``."""
    return {
        name: getattr(args, name)
        for name in model.model_fields
        if name not in skip and getattr(args, name, None) is not None
    }
