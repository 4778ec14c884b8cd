"""One option table for ``reflectvlm dagger`` / ``dagger-eval`` and their API bodies:
the API takes every option the command line takes (but those that make no sense over
HTTP, listed here with the reason), a config's command line parses back into the same
config, and what a request asks for reaches the config the API's runner builds (and
the command line it starts)."""

from __future__ import annotations

import argparse
import dataclasses
import shlex

import pytest
from pydantic import ValidationError

from orchestrator.cli import build_parser
from orchestrator.dagger.config import DaggerConfig, EvalSpec
from orchestrator.dagger.service import DaggerEvalRequest, DaggerRunner, DaggerRunRequest

# the options of `reflectvlm dagger` the API does not take, and why
DAGGER_CLI_ONLY = {
    "help": "argparse's own",
    "out_dir": "--out: over HTTP the run directory is <runs_dir>/dagger/<name>, from the body's name",
    "queue": "--queue: the runs of an API enqueue on the queue of its worker settings",
    "redis_url": "--redis-url: likewise, the Redis of its worker settings",
    "quiet": "--quiet: a run the API starts never shows progress bars (it is always passed)",
    "stop_grace": "--stop-grace: how the process stops on Ctrl-C or SIGTERM, not what it runs (an API run keeps "
                  "the default)",
}
# the options of `reflectvlm dagger-eval` the API does not take, and why
EVAL_CLI_ONLY = {
    "help": "argparse's own",
    "run": "the run directory: over HTTP the run's id in the path",
    "iteration": "--iteration: over HTTP the body's `iterations` list",
    "quiet": "--quiet: an evaluation the API starts never shows progress bars",
    "stop_grace": "--stop-grace: how the process stops on Ctrl-C or SIGTERM, not what it evaluates (an API "
                  "evaluation keeps the default)",
}


def subparser(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def dests(parser: argparse.ArgumentParser) -> set[str]:
    return {a.dest for a in parser._actions}


def test_the_api_takes_every_option_reflectvlm_dagger_takes():
    cli = dests(subparser("dagger"))
    api = set(DaggerRunRequest.model_fields) - {"name"}
    assert DAGGER_CLI_ONLY.keys() <= cli  # the exceptions are options (a renamed one must be renamed here)
    assert cli - DAGGER_CLI_ONLY.keys() == api
    assert {"seed", "lora_rank", "held_out_from", "reflect_rounds", "train_threads", "max_examples",
            "checkpoint_every", "eval_examples", "eval_concurrency", "rollout_timeout_s"} <= api
    eval_cli = dests(subparser("dagger-eval"))
    assert EVAL_CLI_ONLY.keys() <= eval_cli
    assert eval_cli - EVAL_CLI_ONLY.keys() == set(DaggerEvalRequest.model_fields) - {"iterations"}


def test_the_apis_defaults_and_bounds_are_the_command_lines():
    args = subparser("dagger").parse_args(["--out", "x"])
    for name, field in DaggerRunRequest.model_fields.items():
        if name != "name":
            default = field.get_default(call_default_factory=True)
            assert (default or None) == (getattr(args, name) or None), name  # [] over HTTP, None on the command line
    body = {"name": "r"}
    for name, bad in (("reflect_rounds", 99), ("lora_rank", 0), ("seed", -1), ("train_threads", 0),
                      ("eval_concurrency", 65), ("iterations", 0), ("tower_lr", -1.0), ("p", 1.5)):
        with pytest.raises(ValidationError, match=name):
            DaggerRunRequest.model_validate({**body, name: bad})
    assert DaggerRunRequest.model_validate({**body, "tower_lr": 0}).tower_lr == 0  # 0 keeps the tower frozen
    with pytest.raises(ValueError, match=r"reflect_rounds must be 1\.\.5, got 9"):
        DaggerConfig.from_args(subparser("dagger").parse_args(["--out", "x", "--reflect-rounds", "9"]))
    with pytest.raises(ValidationError, match="reflect_rounds"):
        DaggerEvalRequest.model_validate({"modes": ["propose"], "reflect_rounds": 0})


def every_option_argv(tmp_path) -> list[str]:
    """``reflectvlm dagger`` with every option away from its default."""
    for name in ("init", "data", "dynamics"):
        (tmp_path / name).mkdir()
    return ["--out", str(tmp_path / "run"), "--iterations", "3", "--trajectories", "7", "--workers", "0",
            "--p", "0.25", "--horizon", "2", "--init", str(tmp_path / "init"), "--data", str(tmp_path / "data"),
            "--data", str(tmp_path / "data"), "--tasks", "seeds:3-8", "--init-seeds", "2", "--max-steps", "3",
            "--image-size", "64", "--no-reflect-data", "--lora", "--lora-rank", "4", "--epochs", "2.5",
            "--batch-size", "4", "--lr", "0.001", "--tower-lr", "0", "--readout-weight", "0.5",
            "--train-threads", "2", "--max-examples", "9", "--expert-examples", "3", "--checkpoint-every", "50",
            "--report-to", "tensorboard",
            "--held-out-from", "800", "--eval-examples", "4", "--eval-tasks", "1", "--eval-seeds", "2",
            "--eval-modes", "propose,reflect-sim", "--eval-modes", "reflect-diffusion", "--eval-max-steps", "2",
            "--eval-concurrency", "2", "--vlm-url", "http://127.0.0.1:1", "--sim-url", "http://127.0.0.1:2",
            "--sim-url", "http://127.0.0.1:3", "--dynamics-url", "http://127.0.0.1:4", "--dynamics-checkpoint",
            str(tmp_path / "dynamics"), "--seed", "7", "--coin-key", "first.0123abcd", "--rollout-timeout", "30",
            "--reflect-rounds", "3"]


def test_a_config_from_the_command_line_makes_a_command_line_that_gives_it_again(tmp_path):
    parser = subparser("dagger")
    config = DaggerConfig.from_args(parser.parse_args(every_option_argv(tmp_path)))
    at_default = [o.name for o in config.options() if o.flag and getattr(config, o.name) == o.default]
    assert at_default == []  # the argv above covers every option
    assert config.eval_modes == ("propose", "reflect-sim", "reflect-diffusion") and config.reflect_data is False
    argv = shlex.split(config.command())
    assert argv[:2] == ["reflectvlm", "dagger"]
    again = DaggerConfig.from_args(parser.parse_args(argv[2:]))
    assert again == config and again.fingerprint() == config.fingerprint()
    least = ["--out", str(tmp_path / "d"), "--init", str(tmp_path / "init")]
    default = DaggerConfig.from_args(parser.parse_args(least))
    assert default.command() == shlex.join(["reflectvlm", "dagger", *least])  # only what differs from the defaults
    assert "reflect_rounds" not in default.to_json()  # a record without it is the default's: old runs resume
    assert "report_to" not in default.to_json() and config.report_to == ("tensorboard",)
    assert "report_to" in DaggerConfig.resumable_changes()  # a resumed run may report elsewhere
    with pytest.raises(SystemExit):  # argparse: invalid choice, the valid ones named
        parser.parse_args([*least, "--report-to", "wandb"])
    with pytest.raises(ValueError, match=r"report_to must be one of tensorboard, got wandb"):
        dataclasses.replace(default, report_to=("wandb",))

    eval_parser = subparser("dagger-eval")
    spec = EvalSpec.from_args(eval_parser.parse_args(
        ["run", "--modes", "propose,reflect-sim", "--tasks", "3", "--seeds", "2", "--max-steps", "4",
         "--concurrency", "2", "--torch-threads", "2", "--vlm-url", "http://127.0.0.1:1", "--sim-url",
         "http://127.0.0.1:2", "--dynamics-url", "http://127.0.0.1:3", "--dynamics-url", "http://127.0.0.1:4",
         "--dynamics-checkpoint", str(tmp_path / "dynamics"), "--reflect-rounds", "2"]))
    assert [o.name for o in spec.options() if o.flag and getattr(spec, o.name) == o.default] == []
    assert EvalSpec.from_args(eval_parser.parse_args(["run", *spec.to_argv()])) == spec
    with pytest.raises(ValueError, match=r"unknown eval mode\(s\) \['fly'\]"):
        EvalSpec.from_args(eval_parser.parse_args(["run", "--modes", "propose,fly"]))


def test_a_request_reaches_the_config_the_runner_builds_and_the_command_it_starts(tmp_path):
    (tmp_path / "models" / "tiny").mkdir(parents=True)
    runner = DaggerRunner(tmp_path / "runs", repo_root=tmp_path)
    new = dict(seed=7, lora_rank=4, held_out_from=800, reflect_rounds=3, train_threads=2, max_examples=9,
               checkpoint_every=50, eval_examples=7, eval_concurrency=3, rollout_timeout_s=30.0)
    req = DaggerRunRequest.model_validate({"name": "r", "init": "models/tiny", "tasks": "seeds:3-8",
                                           "tower_lr": 0, "eval_modes": ["reflect-sim"], **new})
    config = runner.config(req)
    assert {k: getattr(config, k) for k in new} == new
    assert config.out_dir == str((tmp_path / "runs" / "r").resolve())
    assert config.init == str(tmp_path / "models" / "tiny")  # relative: to the repository root
    assert config.tower_lr == 0 and config.eval_modes == ("reflect-sim",)
    assert EvalSpec.of_config(config).reflect_rounds == 3  # the evaluation's planners reflect 3 rounds
    child = subparser("dagger").parse_args(config.to_argv())  # what `reflectvlm dagger` is started with
    assert DaggerConfig.from_args(child) == config
    assert runner.config(DaggerRunRequest.model_validate({"name": "r", "init": "models/tiny"})) == dataclasses.replace(
        config, **{k: DaggerConfig.__dataclass_fields__[k].default for k in new}, tasks="seeds:0-899",
        tower_lr=None, eval_modes=None)
    with pytest.raises(ValueError, match="is not a checkpoint directory"):
        runner.config(DaggerRunRequest.model_validate({"name": "r", "init": "models/nothing"}))

    spec = EvalSpec.from_request(DaggerEvalRequest.model_validate(
        {"modes": ["propose"], "tasks": 2, "reflect_rounds": 2, "threads": 3, "dynamics_checkpoint": "models/tiny"}),
        runner._path)
    assert (spec.reflect_rounds, spec.threads, spec.tasks) == (2, 3, 2)
    assert spec.dynamics_checkpoint == str(tmp_path / "models" / "tiny")


def test_dagger_eval_passes_its_reflect_rounds_to_the_planners(tmp_path, checkpoint, monkeypatch):
    """The evaluation's planners get ``reflect_rounds`` (the real evaluation, one step)."""
    import orchestrator.dagger.evaluation as evaluation
    from tests.orchestrator.dagger_helpers import settings_for

    built = []
    create_planner = evaluation.create_planner

    def recording(mode, **deps):
        planner = create_planner(mode, **deps)
        built.append((mode, deps["reflect_rounds"], planner))
        return planner

    monkeypatch.setattr(evaluation, "create_planner", recording)
    spec = EvalSpec(modes=("reflect-sim",), tasks=1, max_steps=1, reflect_rounds=3, horizon=2)
    kept = evaluation.evaluate_policy(checkpoint, "v", spec, tmp_path / "eval", settings_for("no-redis-needed"),
                                      progress=False)
    assert kept["modes"]["reflect-sim"]["completed"] == 1
    assert built and all(rounds == 3 for _, rounds, _ in built)
    assert all(getattr(planner, "rounds", None) == 3 for _, _, planner in built), [vars(p) for *_, p in built]
