"""The commands' ``--help``: what the command does and its flags, at most 60 lines of 80 columns.

tyro parses the flags; the help is drawn here from the same dataclasses (each field's docstring and
default), so it cannot drift from the parser. ``--help`` shows the command's common flags with their
defaults and names the others; ``--help-all`` shows every flag.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import re
import sys
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Sequence

import tyro

WIDTH = 80
"""Columns every line of the help fits."""
MAX_LINES = 60
"""Lines of ``--help`` at most (``--help-all`` has no limit)."""
FLAG_COLUMN = 26
"""Where a flag's description starts."""
HELP_FLAGS = ("-h", "--help")
ALL_FLAG = "--help-all"
_POSITIONAL = typing.get_args(tyro.conf.Positional[int])[1:]


@dataclasses.dataclass(frozen=True)
class Flag:
    """One command-line flag as the help shows it."""

    name: str
    """``--episodes``; a switch ``--[no-]progress``; a positional argument its metavar."""
    metavar: str
    """N, X, PATH, {a,b}; empty for a switch or a positional argument."""
    default: str | None
    """The default as shown (None: not shown)."""
    help: str
    """The field's docstring on one line."""
    group: str = ""
    """The heading the flag is listed under ("" for the command's own flags)."""
    positional: bool = False


def readable_float(x: float) -> str:
    """A default as help shows it: ``1/240`` for 0.004166666666666667, otherwise the shortest repr."""
    text = repr(float(x))
    if len(text) > 8 and x != 0:
        n = round(1 / x)
        if abs(n) >= 2 and 1 / n == x:
            return f"1/{n}"
        return f"{x:.6g}"
    return text


def readable_int(x: int) -> str:
    """An integer default as help shows it: ``1_000_000`` from 100,000 on."""
    return f"{x:_}" if abs(x) >= 100_000 else str(x)


def format_default(value: Any) -> str | None:
    """A default as the help shows it; None where it shows none (None itself, a switch's)."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, float):
        return readable_float(value)
    if isinstance(value, int):
        return readable_int(value)
    if isinstance(value, tuple):
        return " ".join(format_default(v) or "" for v in value) if value else "none"
    return str(value)


def metavar(tp: Any) -> str:
    """What a flag of type ``tp`` takes: N (int), X (float), PATH, TEXT, {a,b} (a choice), X Y Z (a tuple)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return metavar(args[0])
    if origin in (typing.Union, types.UnionType):
        return "|".join(metavar(a) for a in args if a is not type(None))
    if origin is typing.Literal:
        return str(args[0]) if len(args) == 1 else "{" + ",".join(map(str, args)) + "}"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"{metavar(args[0])} ..."
        return " ".join(metavar(a) for a in args)
    return {int: "N", float: "X", str: "TEXT", Path: "PATH", bool: ""}.get(tp, "VALUE")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string under it) as :func:`plain` text, over ``cls`` and its bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            node = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0]
        except (OSError, TypeError, SyntaxError, IndexError):
            continue
        body = getattr(node, "body", [])
        for a, b in zip(body, body[1:]):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)
            ):
                docs[a.target.id] = plain(b.value.value)
    return docs


def plain(text: str) -> str:
    """A docstring as help text: one line, without reST markup (``x`` and :func:`x` become x)."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text).replace("``", "")
    return " ".join(text.split())


def flags_of(cls: type, defaults: Any = None, groups: dict[str, str] | None = None, group: str = "") -> list[Flag]:
    """The flags of dataclass ``cls`` (defaults from the instance ``defaults``, else the fields'),
    nested dataclasses flattened without a prefix (tyro's ``OmitArgPrefixes``), each flag listed
    under ``groups[field]`` (a nested dataclass's field: all its flags), else its parent's ``group``."""
    hints = typing.get_type_hints(cls, include_extras=True)
    docs = field_docs(cls)
    out: list[Flag] = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        value = getattr(defaults, f.name) if defaults is not None else f.default
        inner = typing.get_args(tp)[0] if typing.get_origin(tp) is typing.Annotated else tp
        if dataclasses.is_dataclass(inner):
            out += flags_of(inner, value, groups, (groups or {}).get(f.name, group))
            continue
        extras = typing.get_args(tp)[1:] if typing.get_origin(tp) is typing.Annotated else ()
        name, group_of = f.name.replace("_", "-"), (groups or {}).get(f.name, group)
        if any(m in _POSITIONAL for m in extras):
            out.append(Flag(f.name.upper(), "", None, docs.get(f.name, ""), group_of, positional=True))
        elif inner is bool:
            shown = "on" if value is True else "off" if value is False else None
            out.append(Flag(f"--[no-]{name}", "", shown, docs.get(f.name, ""), group_of))
        else:
            out.append(Flag(f"--{name}", metavar(tp), format_default(value), docs.get(f.name, ""), group_of))
    return out


def _wrap(text: str, width: int = WIDTH, indent: str = "", first: str | None = None) -> list[str]:
    """``text`` wrapped at spaces to ``width`` (words longer than a line stay whole)."""
    return textwrap.wrap(
        text,
        width,
        initial_indent=indent if first is None else first,
        subsequent_indent=indent,
        break_long_words=False,
        break_on_hyphens=False,
    ) or [indent if first is None else first]


def describe_flag(flag: Flag) -> list[str]:
    """A flag's lines: its name and metavar, then its description and default from ``FLAG_COLUMN``."""
    head = f"  {flag.name}{' ' + flag.metavar if flag.metavar else ''}"
    text = flag.help.rstrip(".") + (f" (default: {flag.default})" if flag.default is not None else "")
    pad = " " * FLAG_COLUMN
    if len(head) <= FLAG_COLUMN - 2:
        return _wrap(text, indent=pad, first=head.ljust(FLAG_COLUMN))
    return [head, *_wrap(text, indent=pad)]


def paragraphs(text: str) -> list[str]:
    """A docstring's lines at :data:`WIDTH`: prose paragraphs re-wrapped, indented lines (examples,
    tables) kept as they are."""
    out: list[str] = []
    prose: list[str] = []

    def flush():
        if prose:
            out.extend(_wrap(" ".join(prose)))
            prose.clear()

    for line in textwrap.dedent(text).strip("\n").splitlines():
        if not line.strip():
            flush()
            if out and out[-1] != "":
                out.append("")
        elif line.startswith(" "):
            flush()
            out.append(line.rstrip())
        else:
            prose.append(line.strip())
    flush()
    return out


def render(
    prog: str,
    summary: str,
    flags: Sequence[Flag],
    shown: Sequence[str] | None = None,
    more: str = "",
    full: bool = False,
    other: str = "other",
) -> str:
    """The help text: ``usage:``, ``summary`` (a docstring), the positional arguments and flags.

    ``shown``: the flags ``--help`` describes, in this order (their names without ``--`` or
    ``--[no-]``); it names the others by group (``other``: those of no group) after the line
    ``more``. ``full`` (``--help-all``): every flag described, by group."""
    positional = [f for f in flags if f.positional]
    options = [f for f in flags if not f.positional]
    usage = " ".join(["usage:", prog, *(f.name for f in positional), "[flags]"])
    lines = [*_wrap(usage, indent="    ", first=""), "", *paragraphs(summary), ""]
    if positional:
        lines.append("arguments:")
        for f in positional:
            lines += describe_flag(f)
        lines.append("")

    def key(f: Flag) -> str:
        return f.name.replace("--[no-]", "").lstrip("-")

    lines.append("flags:")
    lines += describe_flag(Flag("-h, --help", "", None, f"This help; {ALL_FLAG}: every flag with its default"))
    if full or shown is None:
        groups: list[str] = []
        for f in options:
            if f.group not in groups:
                groups.append(f.group)
        for group in groups:
            if group:
                lines += ["", f"{group}:"]
            for f in options:
                if f.group == group:
                    lines += describe_flag(f)
        return "\n".join(lines).rstrip() + "\n"
    by_key = {key(f): f for f in options}
    for name in shown:
        lines += describe_flag(by_key[name])
    rest = [f for f in options if key(f) not in set(shown)]
    if rest:
        lines += ["", *_wrap(more or f"more flags ({ALL_FLAG} describes each):")]
        names: dict[str, list[str]] = {}
        for f in rest:
            names.setdefault(f.group or other, []).append(f.name)
        for group, items in names.items():
            lines += _wrap(" ".join(items), indent="    ", first=f"  {group}: ")
    return "\n".join(lines).rstrip() + "\n"


def wants_help(argv: Sequence[str]) -> str | None:
    """ "all" where ``argv`` asks for every flag, "short" for ``-h`` / ``--help``, else None."""
    if ALL_FLAG in argv:
        return "all"
    if any(a in HELP_FLAGS for a in argv):
        return "short"
    return None


def parse(
    cls: type,
    argv: Sequence[str] | None = None,
    *,
    summary: str,
    default: Any = None,
    shown: Sequence[str] | None = None,
    more: str = "",
    groups: dict[str, str] | None = None,
    other: str = "other",
    registry: Any = None,
) -> Any:
    """tyro's parse of ``argv`` (default ``sys.argv[1:]``) into ``cls``; ``--help`` / ``--help-all``
    print :func:`render`'s text and exit 0 instead."""
    argv = list(sys.argv[1:] if argv is None else argv)
    asked = wants_help(argv)
    if asked is not None:
        flags = flags_of(cls, default, groups)
        sys.stdout.write(render(sys.argv[0] or cls.__name__, summary, flags, shown, more, full=asked == "all", other=other))
        sys.stdout.flush()
        raise SystemExit(0)
    return tyro.cli(cls, args=argv, default=default, description=summary, registry=registry)


__all__ = ["Flag", "flags_of", "render", "parse", "wants_help", "readable_float", "readable_int", "format_default", "field_docs"]
