"""What a DAgger run and an evaluation of its checkpoints are asked to do, each written
once as an option table (:mod:`orchestrator.dagger.options`): :class:`DaggerConfig` is
``reflectvlm dagger``'s options and ``POST /v1/dagger/runs``'s body, :class:`EvalSpec`
``reflectvlm dagger-eval``'s and ``POST /v1/dagger/runs/{id}/evaluations``'s."""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import dataclass
from pathlib import Path

from services.common.schemas import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE
from services.common.settings import VLMServerSettings
from services.common.training_log import REPORTERS
from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, HELD_OUT_FROM, TRAIN_SEEDS, is_held_out, task_set

from ..episode import MAX_STEPS
from ..planners.vlm import DEFAULT_HORIZON, DEFAULT_REFLECT_ROUNDS, MAX_REFLECT_ROUNDS
from .options import REQUIRED, Options, option

DEFAULT_EVAL_MODES = ("propose", "reflect-sim")
DEFAULT_INIT = VLMServerSettings.model_fields["checkpoint"].default  # the shipped policy
EVAL_SET_SIZE = 100  # eval100: the evaluation tasks a DAgger evaluation takes the first N of
MAX_EPISODE_STEPS = 500  # the step limit a DAgger rollout or evaluation episode may be given
MAX_WORKERS = 64  # local worker processes, evaluation episodes at a time
REFLECT_ROUNDS_HELP = "reflect-* modes: reflect again on a revised plan, up to R rounds per step (the paper: 1)"


@dataclass(frozen=True)
class DaggerConfig(Options):
    """What ``reflectvlm dagger`` was asked to do. Paths are made absolute."""

    out_dir: str = option(REQUIRED, "--out", "run directory, e.g. runs/dagger/NAME (a rerun resumes it)",
                          path=True, http=False)  # over HTTP: <runs_dir>/dagger/<name>
    iterations: int = option(1, "--iterations", "DAgger iterations K", ge=1, le=100, resumable=True)
    trajectories: int = option(100, "--trajectories", "rollout jobs N per iteration", ge=1, le=100_000)
    workers: int = option(1, "--workers", "local worker processes to start (0: external workers)", ge=0,
                          le=MAX_WORKERS, note="0: external workers", resumable=True)
    p: float = option(0.5, "--p", "probability of executing the learner's action", ge=0, le=1)
    horizon: int = option(DEFAULT_HORIZON, "--horizon", "reflection horizon H (relabelling and reflect-sim)", ge=1,
                          le=50)
    init: str = option(DEFAULT_INIT, "--init", "checkpoint of iteration 1's policy", path=True)
    data: tuple[str, ...] = option((), "--data", "expert data (collect output dirs) in every training set", path=True)
    tasks: str = option(f"seeds:0-{HELD_OUT_FROM - 1}", "--tasks",
                        "boards the rollouts use (training seeds only; hard:<a>-<b>: those with 5 or more pieces, "
                        "as eval100's)")
    init_seeds: int = option(5, "--init-seeds", "init seeds 0..N-1 a rollout picks from", ge=1, le=1000)
    max_steps: int = option(MAX_STEPS, "--max-steps", "step limit of a rollout", ge=1, le=MAX_EPISODE_STEPS)
    image_size: int = option(224, "--image-size", "square frame side in pixels", ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE)
    reflect_data: bool = option(True, "--no-reflect-data", "train without the reflect examples")
    lora: bool = option(False, "--lora", "fine-tune LoRA adapters instead of all weights")
    lora_rank: int = option(16, "--lora-rank", "rank of the LoRA adapters (with --lora)", ge=1)
    epochs: float = option(1.0, "--epochs", "training epochs per iteration", gt=0)
    batch_size: int = option(16, "--batch-size", "training batch size", ge=1)
    lr: float = option(1e-4, "--lr", "learning rate of the fine-tuning", gt=0)
    tower_lr: float | None = option(None, "--tower-lr", "the vision tower's own learning rate (default: --lr)",
                                    ge=0, note="0: the tower stays as it is")
    readout_weight: float = option(0.0, "--readout-weight",
                                   "weight of the colour-list read-out's auxiliary loss (as train-vlm's)", ge=0)
    train_threads: int = option(1, "--train-threads", "torch threads of training and evaluation", ge=1,
                                resumable=True)
    max_examples: int = option(0, "--max-examples", "subsample each training set (0: all)", ge=0, note="0: all")
    expert_examples: int = option(0, "--expert-examples", "expert examples drawn into each round's training set "
                                  "beside all DAgger samples (0: all)", ge=0, note="0: all")
    checkpoint_every: int = option(200, "--checkpoint-every", "training steps between resume points", ge=0,
                                   note="0: none", resumable=True)
    report_to: tuple[str, ...] = option((), "--report-to", "also write each iteration's training curves to this "
                                        "(repeatable; tensorboard: iter_K/checkpoint/tensorboard); "
                                        "iter_K/checkpoint/metrics.jsonl is always written",
                                        choices=tuple(REPORTERS), resumable=True, omit_default=True)
    held_out_from: int = option(HELD_OUT_FROM, "--held-out-from", "task seeds >= this are held out of training",
                                ge=1, le=TRAIN_SEEDS.stop)
    eval_examples: int = option(500, "--eval-examples", "held-out propose states scored after training", ge=0)
    eval_tasks: int = option(10, "--eval-tasks", "evaluate on the first N tasks of eval100 (0: none)", ge=0,
                             le=EVAL_SET_SIZE, note="0: no evaluation")
    eval_seeds: int = option(1, "--eval-seeds", "seed runs of the evaluation (1..5)", ge=1, le=len(EVAL_INIT_SEEDS))
    eval_modes: tuple[str, ...] | None = option(  # None: DEFAULT_EVAL_MODES (propose only without reflect data)
        None, "--eval-modes", "test modes (default: propose,reflect-sim; propose with --no-reflect-data)", modes=True,
        label="eval mode")
    eval_max_steps: int = option(MAX_STEPS, "--eval-max-steps", "step limit of an evaluation episode", ge=1,
                                 le=MAX_EPISODE_STEPS)
    eval_concurrency: int = option(1, "--eval-concurrency", "evaluation episodes at a time", ge=1, le=MAX_WORKERS,
                                   resumable=True)
    vlm_url: str | None = option(None, "--vlm-url",
                                 "a vlm_server to reload with each new checkpoint (and evaluate through)",
                                 resumable=True)
    sim_urls: tuple[str, ...] = option((), "--sim-url", "sim worker URL(s) for evaluation and local workers",
                                       resumable=True)
    dynamics_url: str | None = option(None, "--dynamics-url", "a dynamics_server for the reflect-diffusion "
                                      "evaluation (default: the dynamics checkpoint in process)", resumable=True)
    dynamics_checkpoint: str | None = option(None, "--dynamics-checkpoint", "dynamics checkpoint for an in-process "
                                             "reflect-diffusion evaluation (default: REFLECTVLM_DYN_CHECKPOINT)",
                                             path=True)
    seed: int = option(0, "--seed", "seed of the job sampling and the training", ge=0)
    coin_key: str | None = option(None, "--coin-key", "what the rollouts' learner/expert coins are seeded with "
                                  "beside --seed (default: the run's key, from its name and directory; "
                                  "dagger-restore keeps the exported run's)", omit_default=True)
    poll_s: float = option(0.5, None, "seconds between looks at the queue while rollouts run", gt=0, resumable=True)
    rollout_timeout_s: float = option(0.0, "--rollout-timeout", "seconds to wait for rollouts (0: no limit)", ge=0,
                                      note="0: no limit", resumable=True)
    reflect_rounds: int = option(DEFAULT_REFLECT_ROUNDS, "--reflect-rounds", REFLECT_ROUNDS_HELP, ge=1,
                                 le=MAX_REFLECT_ROUNDS, omit_default=True)

    def __post_init__(self) -> None:
        self._settle()
        checks = [(Path(self.init).is_dir(), f"--init {self.init} is not a checkpoint directory")]
        checks += [(Path(d).exists(), f"--data {d} does not exist (expected a `reflectvlm collect` output)")
                   for d in self.data]
        if self.dynamics_checkpoint is not None:
            checks.append((Path(self.dynamics_checkpoint).is_dir(),
                           f"--dynamics-checkpoint {self.dynamics_checkpoint} is not a checkpoint directory"))
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        bad = [s for s in self.task_seeds() if is_held_out(s, self.held_out_from)]
        if bad:
            raise ValueError(f"--tasks {self.tasks} has held-out seeds ({bad[:3]}...; held out: "
                             f"{self.held_out_from}-999 and the evaluation range): DAgger rolls out on training "
                             f"boards only")

    @property
    def name(self) -> str:
        return Path(self.out_dir).name

    @property
    def run_key(self) -> str:
        """The run part of every job key: the name and a hash of the directory, so two
        runs with one name in different directories never share jobs."""
        return f"{self.name}.{hashlib.sha1(self.out_dir.encode()).hexdigest()[:8]}"

    @property
    def modes(self) -> tuple[str, ...]:
        if self.eval_modes is not None:
            return self.eval_modes
        return DEFAULT_EVAL_MODES if self.reflect_data else ("propose",)

    def task_seeds(self) -> list[int]:
        return task_set(self.tasks)

    def to_json(self) -> dict:
        out = self.record()
        out["eval_modes"] = list(self.modes)
        return out

    def fingerprint(self) -> str:
        resumable = self.resumable_changes()
        fields_ = {k: v for k, v in self.to_json().items() if k not in resumable}
        return hashlib.sha256(json.dumps(fields_, sort_keys=True).encode()).hexdigest()[:16]

    def command(self) -> str:
        """The ``reflectvlm dagger`` command line that makes this request."""
        return shlex.join(["reflectvlm", "dagger", *self.to_argv()])


@dataclass(frozen=True)
class EvalSpec(Options):
    """How a DAgger checkpoint is evaluated: which modes on the first ``tasks`` tasks of
    eval100, with which clients (URLs, else everything in process)."""

    modes: tuple[str, ...] = option(REQUIRED, "--modes", "test modes, e.g. reflect-diffusion", modes=True,
                                    label="eval mode")
    tasks: int = option(EVAL_SET_SIZE, "--tasks", "the first N tasks of eval100", ge=1, le=EVAL_SET_SIZE,
                        note="the first N tasks of eval100", label="eval tasks")
    seeds: int = option(1, "--seeds", "seed runs (1..5)", ge=1, le=len(EVAL_INIT_SEEDS), label="eval seeds")
    max_steps: int = option(MAX_STEPS, "--max-steps", "step limit of an episode", ge=1, le=MAX_EPISODE_STEPS)
    concurrency: int = option(1, "--concurrency", "episodes at a time", ge=1, le=MAX_WORKERS)
    threads: int = option(1, "--torch-threads", "torch threads of an in-process VLM", ge=1)
    horizon: int | None = option(None, None, "None: the run's (add_evaluation), else the planners' default", ge=1)
    vlm_url: str | None = option(None, "--vlm-url",
                                 "a vlm_server to evaluate through (reloaded with each iteration's checkpoint)")
    sim_urls: tuple[str, ...] = option((), "--sim-url", "sim worker URL(s) (default: the simulator in process)")
    dynamics_urls: tuple[str, ...] = option((), "--dynamics-url", "dynamics server URL(s) for reflect-diffusion "
                                            "(default: the dynamics checkpoint in process)")
    dynamics_checkpoint: str | None = option(None, "--dynamics-checkpoint",
                                             "dynamics checkpoint in process (default: REFLECTVLM_DYN_CHECKPOINT)",
                                             path=True)
    reflect_rounds: int = option(DEFAULT_REFLECT_ROUNDS, "--reflect-rounds", REFLECT_ROUNDS_HELP, ge=1,
                                 le=MAX_REFLECT_ROUNDS, omit_default=True)

    def __post_init__(self) -> None:
        if not self.modes:
            raise ValueError("at least one eval mode is needed")
        self._settle()
        if self.dynamics_checkpoint is not None and not Path(self.dynamics_checkpoint).is_dir():
            raise ValueError(f"dynamics checkpoint {self.dynamics_checkpoint} is not a checkpoint directory")

    @classmethod
    def of_config(cls, c: DaggerConfig) -> EvalSpec:
        return cls(modes=c.modes, tasks=c.eval_tasks, seeds=c.eval_seeds, max_steps=c.eval_max_steps,
                   concurrency=c.eval_concurrency, threads=c.train_threads, horizon=c.horizon, vlm_url=c.vlm_url,
                   sim_urls=c.sim_urls, dynamics_urls=(c.dynamics_url,) if c.dynamics_url else (),
                   dynamics_checkpoint=c.dynamics_checkpoint, reflect_rounds=c.reflect_rounds)


__all__ = ["DEFAULT_EVAL_MODES", "DaggerConfig", "EvalSpec"]
