"""What both command lines (``featcache`` and ``glad-train``) share: options built from dataclass fields, the
``--log-format`` option, and library errors reported as one line and an exit code.

A field becomes an option where its metadata has a ``flag`` (``--name``, or ``--name/--no-name`` for a switch). Its
``help`` is the option's help; its type comes from the annotation (``X | None`` as ``X``, a ``Literal`` as a
choice, ``bool`` as a flag), unless the metadata names ``choices`` or a click ``type``; ``multiple`` and
``required`` are click's; ``click`` holds any further ``click.option`` keywords. The default is the field's, and a
field without one is a required option.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from dataclasses import MISSING, Field, fields
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import click

from featcache.errors import FeatcacheError

__all__ = ["choices_of", "click_options", "log_format_option", "reported", "type_hints"]

LOG_FORMATS = ("auto", "text", "json")
_LOG_FORMAT_HELP = "Log lines on stderr: auto is text on a terminal, JSON lines otherwise{}."


@functools.cache
def type_hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of dataclass ``cls`` (string annotations evaluated once)."""
    return get_type_hints(cls)


def _optional_of(hint: Any) -> Any:
    """``X`` for ``X | None``; ``hint`` itself otherwise."""
    if get_origin(hint) in (Union, types.UnionType):
        rest = [arg for arg in get_args(hint) if arg is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return hint


def choices_of(f: Field, hint: Any) -> tuple[Any, ...]:
    """The values field ``f`` (annotated ``hint``) may take: its metadata's ``choices``, or its ``Literal``'s."""
    if "choices" in f.metadata:
        return tuple(f.metadata["choices"])
    inner = _optional_of(hint)
    return get_args(inner) if get_origin(inner) is Literal else ()


def _click_type(f: Field, hint: Any) -> Any:
    if "type" in f.metadata:
        return f.metadata["type"]
    if choices := choices_of(f, hint):
        return click.Choice(choices)
    kind = _optional_of(hint)
    if f.metadata.get("multiple"):
        return get_args(kind)[0]  # tuple[X, ...]: each value an X
    return kind


def _click_option(f: Field, hint: Any) -> Callable[[Callable], Callable]:
    md = f.metadata
    kwargs: dict[str, Any] = {"help": md["help"]}
    kind = _click_type(f, hint)
    if kind is bool:
        if "/" not in md["flag"]:  # a "--x/--no-x" pair is a boolean switch of its own accord
            kwargs["is_flag"] = True
    else:
        kwargs["type"] = kind
    if md.get("multiple"):
        kwargs["multiple"] = True
    if f.default is MISSING or md.get("required"):
        kwargs["required"] = True
    elif f.default is not MISSING:
        default = f.default
        unparse = getattr(kind, "unparse", None)  # a type that parses text shows its default as text
        kwargs["default"] = unparse(default) if unparse is not None and default is not None else default
        if not md.get("multiple"):
            kwargs["show_default"] = default is not None and default is not False
    return click.option(md["flag"], f.name, **(kwargs | md.get("click", {})))


def click_options(*option_classes: type) -> Callable[[Callable], Callable]:
    """Add a command-line option for every field of the dataclasses ``option_classes`` that has a ``flag``, in
    field order."""

    def decorate(command: Callable) -> Callable:
        flagged = [(f, type_hints(cls)[f.name]) for cls in option_classes for f in fields(cls)
                   if f.metadata.get("flag")]
        for f, hint in reversed(flagged):
            command = _click_option(f, hint)(command)
        return command

    return decorate


def log_format_option(note: str = "") -> Callable[[Callable], Callable]:
    """``--log-format auto|text|json``; ``note`` ends its help (``" (featcache's format)"``)."""
    return click.option("--log-format", type=click.Choice(LOG_FORMATS), default="auto", show_default=True,
                        help=_LOG_FORMAT_HELP.format(note))  # fmt: skip


def reported(errors: tuple[type[BaseException], ...] = (FeatcacheError, OSError)) -> Callable[[Callable], Callable]:
    """A command whose ``errors`` become one-line messages and their exit codes: a ``FeatcacheError``'s own
    ``exit_code``, 1 for anything else. A root ``--debug`` parameter shows the traceback instead."""

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(command)
        def run(*args: Any, **kwargs: Any) -> Any:
            try:
                return command(*args, **kwargs)
            except errors as err:
                if click.get_current_context().find_root().params.get("debug"):
                    raise
                failure = click.ClickException(_message(err))
                failure.exit_code = getattr(err, "exit_code", 1)
                raise failure from err

        return run

    return decorate


def _message(err: BaseException) -> str:
    if isinstance(err, OSError) and not isinstance(err, FeatcacheError):
        return f"{err.filename or ''}: {err.strerror or err}"
    return str(err)
