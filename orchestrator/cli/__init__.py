"""``reflectvlm``: serve a service, run a batch evaluation, collect and export data, train, run DAgger.
Thin: each subcommand group's module parses, then calls."""

from __future__ import annotations

import argparse
import sys

from . import dagger, data, evaluate, reflections, serve, train
from .common import DefaultsHelpFormatter


class _Parser(argparse.ArgumentParser):
    """Every (sub)command's ``--help`` shows each option's default, those without a help text too."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        if not kwargs.get("help") and kwargs.get("action") not in ("help", "version"):
            kwargs["help"] = "(default: %(default)s)"
        return super().add_argument(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="reflectvlm", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for group in (serve, evaluate, data, reflections, train):
        group.add_commands(sub)
    dagger.add_dagger_commands(sub)  # worker, dagger, dagger-eval, dagger-export, dagger-table
    return parser


def main(argv: list[str] | None = None) -> int:
    from services.common.settings import SettingsError

    from ..processes import ServiceStartError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SettingsError, ServiceStartError) as exc:  # said in one line: what was wrong and where
        print(f"reflectvlm {args.command}: {exc}", file=sys.stderr)
        return 2
