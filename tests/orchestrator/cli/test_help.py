"""``reflectvlm <cmd> --help`` shows every option's default."""

from __future__ import annotations

import argparse

import pytest

from orchestrator.cli import build_parser, main


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_option_of_every_subcommand_shows_its_default() -> None:
    commands = _subcommands()
    assert {"serve", "up", "eval", "collect", "train-vlm", "dagger", "dagger-eval", "worker"} <= set(commands)
    missing = []
    for name, sub in commands.items():
        formatter = sub._get_formatter()
        assert isinstance(formatter, argparse.ArgumentDefaultsHelpFormatter), name
        for action in sub._actions:
            if not action.option_strings or action.default is argparse.SUPPRESS:
                continue
            shown = formatter._get_help_string(action)
            if "default" not in shown and "(required)" not in shown:
                missing.append(f"{name} {action.option_strings[0]}")
    assert not missing, f"options whose --help shows no default: {missing}"


def test_help_prints_defaults(capsys) -> None:
    with pytest.raises(SystemExit) as done:
        main(["eval", "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--max-steps MAX_STEPS (default: 50)" in text and "--tasks TASKS task set" in text
    assert "(default: eval100)" in text
