"""Option tables: a request written once, as the fields of a frozen dataclass, each an
:class:`Option` record (flag, help, bounds or choices, default, whether it may change
when a run resumes). From the table come the command line's arguments
(:meth:`Options.add_arguments`, :meth:`Options.from_args`), the command line that makes
a request (:meth:`Options.to_argv`), the fields of the API's request model
(:meth:`Options.request_fields`, :meth:`Options.from_request`), the range checks and
the JSON record. :mod:`orchestrator.dagger.config` holds the two tables (``reflectvlm
dagger``, ``reflectvlm dagger-eval``)."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal, Self

from pydantic import Field

from ..planners import check_modes, parse_modes


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()  # the default of an option that must be given
_OPTION = "option"  # the key of a field's Option in its metadata


@dataclass(frozen=True)
class Option:
    """One option of a table. ``name``, ``kind``, ``many``, ``optional`` and ``default``
    come from the dataclass field that holds it."""

    flag: str | None  # the command-line flag; None: a setting of the code, no option (not over HTTP)
    help: str = ""
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    choices: tuple[Any, ...] | None = None
    note: str = ""  # what a value means, said with the bounds in an error ("0: external workers")
    label: str = ""  # the option's name in errors (default: the field's)
    resumable: bool = False  # may change between a run and its resumption (not in the run's fingerprint)
    http: bool = True  # a field of the API's request model
    path: bool = False  # made absolute; over HTTP relative to the repository root
    modes: bool = False  # planner modes: comma-separated on the command line, each one registered
    omit_default: bool = False  # left out of the record at its default (added after records existed)
    name: str = ""
    kind: type = str  # int, float, str or bool (of each item when many)
    many: bool = False  # a tuple: the flag repeated, a list over HTTP
    optional: bool = False  # None is a value (not given)
    default: Any = REQUIRED

    @property
    def what(self) -> str:
        return self.label or self.name

    @property
    def switch(self) -> bool:
        """A flag without a value: it sets a bool to the other value than its default."""
        return self.kind is bool

    def expected(self) -> str:
        """The values allowed, as an error says them: ``1..500``, ``in [0, 1]``, ``>= 0``."""
        if self.choices is not None:
            return f"one of {', '.join(map(str, self.choices))}"
        low = self.ge if self.ge is not None else self.gt
        if low is not None and self.le is not None:
            if self.kind is int and self.ge is not None:
                return f"{low:g}..{self.le:g}"
            return f"in {'[' if self.ge is not None else '('}{low:g}, {self.le:g}]"
        if self.ge is not None:
            return f">= {self.ge:g}"
        if self.gt is not None:
            return f"> {self.gt:g}"
        return f"<= {self.le:g}" if self.le is not None else "any value"

    def allows(self, value: Any) -> bool:
        return ((self.choices is None or value in self.choices)
                and (self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                and (self.le is None or value <= self.le))


def option(default: Any = REQUIRED, flag: str | None = None, help: str = "", **record: Any) -> Any:
    """A dataclass field that is an option of its table (see :class:`Option`)."""
    return dataclasses.field(default=dataclasses.MISSING if default is REQUIRED else default,
                             metadata={_OPTION: Option(flag, help, **record)})


def _shape(hint: Any) -> tuple[type, bool, bool]:
    """(kind, many, optional) of a field's type: ``int``, ``str | None``, ``tuple[str, ...]``."""
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint)
    if optional:
        (hint,) = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is tuple:
        return typing.get_args(hint)[0], True, optional
    return hint, False, optional


@cache
def table(cls: type) -> tuple[Option, ...]:
    """The options of a dataclass, in field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        record = f.metadata.get(_OPTION)
        if record is None:
            raise TypeError(f"{cls.__name__}.{f.name} is not an option: declare it with option(...)")
        kind, many, optional = _shape(hints[f.name])
        default = REQUIRED if f.default is dataclasses.MISSING else f.default
        out.append(dataclasses.replace(record, name=f.name, kind=kind, many=many, optional=optional, default=default))
    return tuple(out)


def _argv_rank(o: Option) -> int:
    """A command line names first the options that take one number or word, then the
    repeatable ones, the switches and the words that may be absent (URLs)."""
    one_value = o.kind in (int, float) or (o.kind is str and not o.optional)
    return 0 if one_value and not o.many and not o.switch else 1


class Options:
    """What a frozen dataclass whose fields are :func:`option` s can do with its table."""

    @classmethod
    def options(cls) -> tuple[Option, ...]:
        return table(cls)

    @classmethod
    def resumable_changes(cls) -> tuple[str, ...]:
        """The fields that may change between a run and its resumption."""
        return tuple(o.name for o in cls.options() if o.resumable)

    def _settle(self) -> None:
        """Called by ``__post_init__``: tuples for the repeatable options, absolute paths,
        then each value checked against its option (a ValueError saying what was expected)."""
        for o in self.options():
            value = getattr(self, o.name)
            if value is None:
                continue
            if o.many:
                value = tuple(value)
            if o.path:
                value = tuple(map(_absolute, value)) if o.many else _absolute(value)
            object.__setattr__(self, o.name, value)
            if o.modes:
                check_modes(value, what=o.what)
            for item in value if o.many else (value,):
                if not o.allows(item):
                    note = f" ({o.note})" if o.note else ""
                    raise ValueError(f"{o.what} must be {o.expected()}{note}, got {item}")

    # the command line --------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """One argument per option with a flag; its dest is the field's name."""
        for o in cls.options():
            if o.flag is None:
                continue
            if o.switch:
                parser.add_argument(o.flag, dest=o.name, action="store_false" if o.default else "store_true",
                                    help=o.help)
                continue
            extra: dict[str, Any] = {"required": True} if o.default is REQUIRED else {
                "default": None if o.many else o.default}
            if o.many:
                extra["action"] = "append"
            if o.choices is not None:
                extra["choices"] = o.choices
            parser.add_argument(o.flag, dest=o.name, type=o.kind, help=o.help,
                                metavar=o.flag.lstrip("-").replace("-", "_").upper(), **extra)

    @classmethod
    def from_args(cls, args: argparse.Namespace, **fields: Any) -> Self:
        """The request the parsed command line makes (``fields``: those it does not hold)."""
        values: dict[str, Any] = {}
        for o in cls.options():
            if o.flag is None or not hasattr(args, o.name):
                continue
            value = getattr(args, o.name)
            if o.many:
                if value is None:
                    value = o.default
                else:
                    value = tuple(parse_modes(value, what=o.what) if o.modes else value)
            values[o.name] = value
        return cls(**values, **fields)

    def to_argv(self) -> list[str]:
        """The command-line options that make this request: each one that differs from its
        default (modes comma-separated, other repeatable options repeated)."""
        argv: list[str] = []
        for o in sorted((o for o in self.options() if o.flag is not None), key=_argv_rank):
            value = getattr(self, o.name)
            if (o.default is not REQUIRED and value == o.default) or value is None:
                continue
            if o.switch:
                argv.append(o.flag)
            elif o.many and o.modes:
                argv += [o.flag, ",".join(value)]
            elif o.many:
                for item in value:
                    argv += [o.flag, str(item)]
            else:
                argv += [o.flag, str(value)]
        return argv

    # the API -------------------------------------------------------------------------

    @classmethod
    def request_fields(cls) -> dict[str, tuple[Any, Any]]:
        """The fields of a pydantic request model (``create_model``) for the options that
        go over HTTP, with their defaults, bounds and help."""
        out: dict[str, tuple[Any, Any]] = {}
        for o in cls.options():
            if o.flag is None or not o.http:
                continue
            kind: Any = Literal[o.choices] if o.choices is not None else o.kind
            if o.many:
                kind = list[kind]
            if o.optional:
                kind = kind | None
            limits = {} if o.many else {k: v for k, v in (("ge", o.ge), ("gt", o.gt), ("le", o.le)) if v is not None}
            description = o.help + (" (relative: the repository root)" if o.path else "")
            if o.default is REQUIRED:
                default = Field(min_length=1, description=description) if o.many else Field(
                    description=description, **limits)
            elif o.many and o.default == ():
                default = Field(default_factory=list, description=description)
            else:
                default = Field(o.default, description=description, **limits)
            out[o.name] = (kind, default)
        return out

    @classmethod
    def from_request(cls, request: Any, resolve: Callable[[str], str], **fields: Any) -> Self:
        """The request a body of the model of :meth:`request_fields` makes; ``resolve``
        makes its paths absolute (``fields``: those the body does not hold)."""
        values: dict[str, Any] = {}
        for o in cls.options():
            if o.flag is None or not o.http or o.name not in type(request).model_fields:
                continue
            value = getattr(request, o.name)
            if o.many:
                value = tuple(value or ()) or (None if o.optional else ())
            if o.path and value is not None:
                value = tuple(map(resolve, value)) if o.many else resolve(value)
            values[o.name] = value
        return cls(**values, **fields)

    # the record ----------------------------------------------------------------------

    def record(self) -> dict[str, Any]:
        """The fields as a dict (``asdict``), without those marked ``omit_default`` that
        are at their default (so records written before they existed stay the same)."""
        out = dataclasses.asdict(self)
        for o in self.options():
            if o.omit_default and out[o.name] == o.default:
                del out[o.name]
        return out


def _absolute(path: str) -> str:
    return str(Path(path).expanduser().resolve())


__all__ = ["REQUIRED", "Option", "Options", "option", "table"]
