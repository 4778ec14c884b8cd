"""The training commands: the VLM (``train-vlm``, ``eval-vlm``, the readers' ``pretrain-*``,
``graft-perception``, ``probe-vlm``), the dynamics model (``train-dynamics``, ``eval-dynamics``)
and the curves of any of them (``plot-training``)."""

from __future__ import annotations

import argparse
import json
import shlex
import threading
from collections.abc import Callable
from pathlib import Path

from services.common.training_log import METRICS_FILE, REPORTERS
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM

from .common import StopOnSignals, same_command

_STOPPING = ("stopping after the current optimizer step (a resume point is written). A second Ctrl-C or SIGTERM "
             "stops at once (the last resume point stays).")
_CUTTING = "stopping now; the last resume point written stays"


def _stoppable(command: str, out: str, train: Callable[[threading.Event], dict]) -> tuple[dict | None, int]:
    """``train(stop)`` with SIGINT and SIGTERM stopping it: the first after the current
    optimizer step with a resume point written, the second at once (the last periodic
    point stays). Returns (the record, 0; 128 + signum when a signal came after the last
    step), or (None, 128 + signum) with how to resume printed: the same command, which
    continues from the point."""
    from services.common.resume import TrainingStopped

    again = same_command(command, f"reflectvlm {command} ... --out {shlex.quote(str(out))} (the same arguments)")
    stop = threading.Event()
    with StopOnSignals(stop, _STOPPING, _CUTTING) as signals:
        try:
            return train(stop), signals.exit_code
        except TrainingStopped as stopped:
            of = f" (phase {stopped.phase})" if stopped.phase else ""
            print(f"stopped at step {stopped.step} of {stopped.total}{of}; resume with: {again}")
        except KeyboardInterrupt:  # the second signal
            print(f"stopped at once: {_last_point(Path(out) / 'resume')}; resume with: {again}")
        return None, signals.exit_code or 130


def _last_point(resume: Path) -> str:
    """What the resume point a cut run left holds, in words."""
    for path in (resume, resume.with_name(f"{resume.name}.old")):
        if (path / "progress.json").exists():
            meta = json.loads((path / "progress.json").read_text())
            where = (f"{meta['epoch']} epoch(s) and {meta.get('batch', 0)} batch(es) done" if "epoch" in meta
                     else f"step {meta.get('step')}")
            return f"the resume point in {path} ({where}) stays"
    return f"no resume point in {resume}: a rerun starts afresh"


def _comma_list(value: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``: the names of a comma-separated option."""
    return [part.strip() for part in value.split(",") if part.strip()]


def _spec(values: list[str]) -> dict:
    """--spec key=value pairs for TinyLlavaSpec: integers, and the vision tower's name."""
    from services.vlm_server.model import VISION_TOWERS

    spec: dict = {}
    for item in values or []:
        key, sep, value = item.partition("=")
        if sep and key == "vision":
            if value not in VISION_TOWERS:
                raise SystemExit(f"--spec vision= expects one of {', '.join(sorted(VISION_TOWERS))}, got {value!r}")
            spec[key] = value
            continue
        if not sep or not value.isdigit():
            raise SystemExit(f"--spec expects key=integer (e.g. text_hidden=160) or vision=<tower>, got {item!r}")
        spec[key] = int(value)
    return spec


def _train_vlm(args: argparse.Namespace) -> int:
    from services.vlm_server.train import TrainConfig, train

    try:
        config = TrainConfig(data=args.data, out=args.out, init=args.init, lora=args.lora, lora_rank=args.lora_rank,
                             epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                             held_out_from=args.held_out_from, eval_examples=args.eval_states, seed=args.seed,
                             threads=args.threads,
                             max_examples=args.max_examples, spec=_spec(args.spec),
                             checkpoint_every=args.checkpoint_every, eval_every=args.eval_every,
                             perception_weight=args.perception_weight,
                             readout_weight=args.readout_weight, teacher_concepts=args.teacher_concepts,
                             concept_noise=args.concept_noise,
                             tower_lr=args.tower_lr, kinds=_comma_list(args.kinds))
        record, code = _stoppable("train-vlm", args.out, lambda stop: train(config, progress=not args.quiet,
                                                                           stop=stop, report_to=args.report_to))
    except ValueError as exc:
        raise SystemExit(f"train-vlm: {exc}") from exc
    if record is not None:
        print(json.dumps({k: record[k] for k in ("steps", "final_loss", "train_seconds", "held_out",
                                                  "model_version")}, indent=2))
    return code


def _eval_vlm(args: argparse.Namespace) -> int:
    import torch

    from services.sim_worker.assembly.tasksets import is_held_out
    from services.vlm_server.model import VLMPolicy
    from services.vlm_server.train import evaluate_accuracy, load_examples

    torch.set_num_threads(args.threads)
    examples = [e for e in load_examples(args.data) if e.kind == args.kind and is_held_out(e.task, args.held_out_from)]
    try:
        metrics = evaluate_accuracy(VLMPolicy.load(args.checkpoint), examples[: args.states], progress=not args.quiet,
                                    true_concepts=args.true_concepts,
                                    true_readings=_comma_list(args.true_readings), split_at=args.split_at)
    except ValueError as exc:
        raise SystemExit(f"eval-vlm: {exc}") from exc
    print(json.dumps(metrics, indent=2))
    return 0


def _pretrain_vision(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.perception import TowerPretraining, pretrain_checkpoint

    torch.set_num_threads(args.threads)
    settings = TowerPretraining(data=args.data, held_out=args.held_out_data, steps=args.steps,
                                batch_size=args.batch_size, lr=args.lr, max_states=args.max_states,
                                held_out_from=args.held_out_from, held_out_states=args.states, seed=args.seed)
    try:
        record = pretrain_checkpoint(settings, args.out, args.init, _spec(args.spec), progress=not args.quiet,
                                     grow=args.grow, report_to=args.report_to)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    print(json.dumps({k: v for k, v in record.items() if k not in ("settings", "libraries", "machine")}, indent=2))
    return 0


def _pretrain_goal_reader(args: argparse.Namespace, settings_type, pretrain, error_prefix: str) -> int:
    """pretrain-heights and pretrain-relations: the same options, settings and report."""
    import torch

    torch.set_num_threads(args.threads)
    settings = settings_type(goals=args.goals, held_out_goals=args.held_out_goals, epochs=args.epochs,
                             batch_size=args.batch_size, lr=args.lr, max_goals=args.max_goals,
                             held_out_from=args.held_out_from, seed=args.seed)
    return _run_reader_pretraining(args, settings, pretrain, error_prefix)


def _run_reader_pretraining(args: argparse.Namespace, settings, pretrain, error_prefix: str) -> int:
    """Train a reader into ``args.out`` from ``args.init``; print its record but the history."""
    try:
        record, code = _stoppable(args.command, args.out, lambda stop: pretrain(
            settings, args.out, args.init, progress=not args.quiet, stop=stop, report_to=args.report_to))
    except ValueError as exc:
        raise SystemExit(f"{error_prefix}{exc}") from exc
    if record is not None:
        print(json.dumps({k: v for k, v in record.items()
                          if k not in ("settings", "libraries", "machine", "history")}, indent=2))
    return code


def _pretrain_heights(args: argparse.Namespace) -> int:
    from services.vlm_server.heights import HeightPretraining, pretrain_heights_checkpoint

    return _pretrain_goal_reader(args, HeightPretraining, pretrain_heights_checkpoint, "")


def _pretrain_concepts(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.perception import ConceptPretraining, pretrain_concepts_checkpoint

    torch.set_num_threads(args.threads)
    settings = ConceptPretraining(data=args.data, held_out=args.held_out_data, states=args.states,
                                  held_out_states=args.held_out_states, held_out_from=args.held_out_from,
                                  seed=args.seed)
    try:
        record = pretrain_concepts_checkpoint(settings, args.out, args.init)
    except ValueError as exc:
        raise SystemExit(f"pretrain-concepts: {exc}") from exc
    print(json.dumps({k: v for k, v in record.items() if k not in ("settings", "libraries", "machine")}, indent=2))
    return 0


def _pretrain_upright(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.upright import UprightPretraining, pretrain_upright_checkpoint

    torch.set_num_threads(args.threads)
    settings = UprightPretraining(data=args.data, held_out=args.held_out_data, states=args.states,
                                  held_out_states=args.held_out_states, epochs=args.epochs, batch_size=args.batch_size,
                                  lr=args.lr, channels=args.channels, crop=args.crop,
                                  held_out_from=args.held_out_from, seed=args.seed)
    return _run_reader_pretraining(args, settings, pretrain_upright_checkpoint, "pretrain-upright: ")


def _pretrain_placed_tops(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.placed_tops import PlacedTopPretraining, pretrain_placed_tops_checkpoint

    torch.set_num_threads(args.threads)
    settings = PlacedTopPretraining(data=args.data, held_out=args.held_out_data, states=args.states,
                                    held_out_states=args.held_out_states, epochs=args.epochs,
                                    batch_size=args.batch_size, lr=args.lr, channels=args.channels,
                                    extra_stages=args.extra_stages, held_out_from=args.held_out_from,
                                    seed=args.seed)
    return _run_reader_pretraining(args, settings, pretrain_placed_tops_checkpoint, "pretrain-placed-tops: ")


def _report_to_argument(parser: argparse.ArgumentParser) -> None:
    """--report-to: where the curves go beside OUT/metrics.jsonl (services.common.training_log.REPORTERS)."""
    parser.add_argument("--report-to", action="append", choices=tuple(REPORTERS), default=[],
                        help=f"also write the training curves to this (repeatable; tensorboard: OUT/tensorboard); "
                             f"OUT/{METRICS_FILE} is always written")


def _plot_training(args: argparse.Namespace) -> int:
    from ..training_curves import plot_training

    try:
        png = plot_training(args.run)
    except (FileNotFoundError, NotADirectoryError) as exc:
        raise SystemExit(f"plot-training: {exc}") from exc
    out = Path(args.out) if args.out else Path(args.run) / "training.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    print(f"wrote {out}")
    return 0


def _goal_reader_arguments(parser: argparse.ArgumentParser, init_help: str, epochs: int, batch_help: str) -> None:
    """The options of the commands that train a reader on rendered goals."""
    parser.add_argument("--goals", action="append", required=True, help="render-goals dir(s) of training boards")
    parser.add_argument("--held-out-goals", action="append", required=True,
                        help="render-goals dir(s) of held-out boards")
    parser.add_argument("--init", required=True, help=init_help)
    parser.add_argument("--out", required=True)
    parser.add_argument("--epochs", type=int, default=epochs)
    parser.add_argument("--batch-size", type=int, default=64, help=batch_help)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--max-goals", type=int, help="training goal frames used (default: all)")
    parser.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quiet", action="store_true")
    _report_to_argument(parser)


def _collected_reader_arguments(parser: argparse.ArgumentParser, init_help: str, states: int, states_help: str,
                                scored_when: str) -> None:
    """The options of the commands that fit a reader on collected frames (their piece_facts)."""
    parser.add_argument("--data", action="append", required=True, help="collect output dir(s) with piece_facts")
    parser.add_argument("--held-out-data", required=True,
                        help=f"collect output dir of held-out boards, {scored_when}")
    parser.add_argument("--init", required=True, help=init_help)
    parser.add_argument("--out", required=True)
    parser.add_argument("--states", type=int, default=states, help=states_help)
    parser.add_argument("--held-out-states", type=int, default=1000)
    parser.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)


def _pretrain_relations(args: argparse.Namespace) -> int:
    from services.vlm_server.relations import RelationPretraining, pretrain_relations_checkpoint

    return _pretrain_goal_reader(args, RelationPretraining, pretrain_relations_checkpoint, "pretrain-relations: ")


def _deepen_planner(args: argparse.Namespace) -> int:
    from services.vlm_server.model import VLMPolicy, deepen_language_model

    policy = VLMPolicy.load(args.init)
    before = policy.model.config.text_config.num_hidden_layers
    try:
        deepen_language_model(policy.model, args.layers)
    except ValueError as exc:
        raise SystemExit(f"deepen-planner: {exc}") from exc
    out = _save_changed_checkpoint(policy, args.init, args.out, "deepen",
                                   {"layers_before": before, "layers_added": args.layers})
    print(f"wrote {out}: {args.init} with {args.layers} more language-model layers "
          f"({before} -> {before + args.layers})")
    return 0


def _average_planners(args: argparse.Namespace) -> int:
    from services.vlm_server.model import VLMPolicy, average_planners

    policies = [VLMPolicy.load(path) for path in args.init]
    try:
        average_planners([p.model for p in policies])
    except ValueError as exc:
        raise SystemExit(f"average-planners: {exc}") from exc
    out = _save_changed_checkpoint(policies[0], args.init[0], args.out, "average", {"averaged": args.init})
    print(f"wrote {out}: the language model and projector averaged over {', '.join(args.init)}, "
          f"the vision tower of {args.init[0]}")
    return 0


def _save_changed_checkpoint(policy, init: str, out: str, name: str, record: dict) -> Path:
    """Save ``policy`` (``init`` changed by a command) to ``out`` with ``init``'s records
    (the readers' and trainers' stay with it) and ``{name}_record.json`` saying what changed."""
    import shutil

    out = Path(out)
    policy.save(out)
    for kept in Path(init).glob("*_record.json"):
        shutil.copyfile(kept, out / kept.name)
    (out / f"{name}_record.json").write_text(json.dumps({"init": init, **record}, indent=2) + "\n")
    return out


def _set_readings(args: argparse.Namespace) -> int:
    from services.vlm_server.model import VLMPolicy
    from services.vlm_server.vision import lacks_concepts

    policy = VLMPolicy.load(args.init)
    tower = policy.model.model.vision_tower
    if lacks_concepts(tower):
        raise SystemExit(f"set-readings: the readings are a board-concepts tower's, {args.init} has "
                         f"{lacks_concepts(tower)}")
    mirrored = None if args.mirrored_readers is None else [
        r for r in _comma_list(args.mirrored_readers) if r != "none"]
    consistent = None if args.consistent_relations is None else args.consistent_relations == "yes"
    try:
        tower.set_readings(consistent, mirrored)
    except ValueError as exc:
        raise SystemExit(f"set-readings: {exc}") from exc
    readings = {"consistent_relations": tower.config.consistent_relations,
                "mirrored_readers": tower.config.mirrored_readers}
    out = _save_changed_checkpoint(policy, args.init, args.out, "readings", readings)
    print(f"wrote {out}: {args.init} read with " + ", ".join(f"{k}={v}" for k, v in readings.items()))
    return 0


def _graft_perception(args: argparse.Namespace) -> int:
    import shutil

    from services.vlm_server.model import GRAFT_READERS, VLMPolicy, graft_perception

    readers = _comma_list(args.readers)
    planner, perception = VLMPolicy.load(args.planner), VLMPolicy.load(args.perception)
    try:
        graft_perception(planner.model, perception.model, readers)
    except ValueError as exc:
        raise SystemExit(f"graft-perception: {exc}") from exc
    out = Path(args.out)
    planner.save(out)
    records: dict[str, list[str]] = {}
    # each reader's record (pretrain-<reader> writes <reader>_record.json) from the checkpoint its weights came
    # from; the training record from the planner
    for reader in (None, *GRAFT_READERS):
        name = f"{reader or 'training'}_record.json"
        grafted = reader is not None and (not readers or reader in readers)
        role, source = ("perception", args.perception) if grafted else ("planner", args.planner)
        if (Path(source) / name).exists():
            shutil.copyfile(Path(source) / name, out / name)
            records.setdefault(role, []).append(name)
    (out / "graft_record.json").write_text(json.dumps({"planner": args.planner, "perception": args.perception,
                                                       "readers": readers or "all", "records": records},
                                                      indent=2) + "\n")
    taken = f"the {', '.join(readers)} reader(s)" if readers else "the readers"
    print(f"wrote {out}: {args.planner} with {taken} of {args.perception}")
    return 0


def _probe_vlm(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.baselines import history_baseline_accuracy
    from services.vlm_server.model import VLMPolicy
    from services.vlm_server.perception import probe_perception

    torch.set_num_threads(args.threads)
    try:
        report = probe_perception(VLMPolicy.load(args.checkpoint), args.train_data[0], args.data, args.held_out_from,
                                  args.train_states, args.states)
        report["history_only_baseline"] = history_baseline_accuracy(args.train_data, args.data, args.held_out_from,
                                                                    args.states)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    print(json.dumps(report, indent=2))
    return 0


def _dyn_spec(values: list[str]) -> dict:
    """--spec key=value pairs for TinyDynamicsSpec (integers, or comma-separated integers)."""
    spec: dict = {}
    for item in values or []:
        key, sep, value = item.partition("=")
        parts = value.split(",")
        if not sep or not all(p.strip().isdigit() for p in parts):
            raise SystemExit(f"--spec expects key=integer or key=a,b,c (e.g. image_size=112, "
                             f"unet_channels=32,64,64), got {item!r}")
        spec[key] = int(parts[0]) if len(parts) == 1 else [int(p) for p in parts]
    return spec


def _train_dynamics(args: argparse.Namespace) -> int:
    from services.dynamics_server.train import DynamicsTrainConfig, train

    try:
        config = DynamicsTrainConfig(
            data=args.data, out=args.out, init=args.init, phase=args.phase, vae_steps=args.vae_steps,
            unet_steps=args.unet_steps, decoder_steps=args.decoder_steps, batch_size=args.batch_size,
            vae_batch_size=args.vae_batch_size, decoder_batch_size=args.decoder_batch_size, lr=args.lr,
            vae_lr=args.vae_lr, decoder_lr=args.decoder_lr, decoder_loss=args.decoder_loss,
            uncond_prob=args.uncond_prob, held_out_from=args.held_out_from, eval_states=args.eval_states,
            max_transitions=args.max_transitions, seed=args.seed, threads=args.threads, spec=_dyn_spec(args.spec),
            num_inference_steps=args.num_inference_steps, guidance_scale=args.guidance_scale,
            image_guidance_scale=args.image_guidance_scale, checkpoint_every=args.checkpoint_every,
            eval_every=args.eval_every,
        )
        record, code = _stoppable("train-dynamics", args.out, lambda stop: train(config, progress=not args.quiet,
                                                                                stop=stop, report_to=args.report_to))
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(str(exc)) from exc
    if record is not None:
        print(json.dumps({k: record[k] for k in ("phases", "held_out_imagined", "train_seconds", "model_version")},
                         indent=2))
    return code


def _eval_dynamics(args: argparse.Namespace) -> int:
    import torch

    from services.dynamics_server.data import load_transitions, split_by_board
    from services.dynamics_server.evaluate import evaluate_checkpoint, write_examples
    from services.dynamics_server.model import DynamicsModel, ModelLoadError

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    try:
        transitions = load_transitions(args.data)
        model = DynamicsModel.load(args.checkpoint)
    except (FileNotFoundError, ValueError, ModelLoadError) as exc:
        raise SystemExit(str(exc)) from exc
    _, held_out = split_by_board(transitions, args.held_out_from)
    if not held_out:
        raise SystemExit(f"no held-out transitions (task seed >= {args.held_out_from}) in {args.data}")
    result = evaluate_checkpoint(model, held_out, args.states, chain=args.chain,
                                 num_inference_steps=args.num_inference_steps, seed=args.seed,
                                 threshold=args.threshold, progress=not args.quiet, keep=args.pictures)
    examples = result.pop("examples", [])
    if args.picture and examples:
        path = write_examples(args.picture, examples, title=f"{model.model_version}: current | action | imagined "
                                                            f"| true ({result['num_inference_steps']} steps)")
        result["picture"] = str(path)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    rows = [("one step, imagined", result["imagined"]),
            ("one step, nothing changes", result["baseline_nothing_changes"])]
    for step in (result.get("chain") or {}).get("by_step", []):
        rows.append((f"chain step {step['step']}, imagined", step["imagined"]))
        rows.append((f"chain step {step['step']}, first frame", step["baseline_first_frame"]))
    print("\n| | states | PSNR | SSIM | changed PSNR | changed SSIM |\n|---|---|---|---|---|---|")
    for name, m in rows:
        print(f"| {name} | {m['states']} | {m['psnr']} | {m['ssim']} | {m['changed_psnr']} | {m['changed_ssim']} |")
    return 0


def add_commands(sub) -> None:
    tr = sub.add_parser("train-vlm", help="behaviour cloning of the VLM on collected LLaVA-format data")
    tr.add_argument("--data", action="append", required=True, help="collect output dir(s) holding llava.json")
    tr.add_argument("--out", required=True, help="checkpoint directory to write (save_pretrained)")
    tr.add_argument("--init", help="start from this checkpoint directory (default: build the embedded model)")
    tr.add_argument("--lora", action="store_true", help="train LoRA adapters instead of all weights")
    tr.add_argument("--lora-rank", type=int, default=16)
    tr.add_argument("--epochs", type=float, default=1.0)
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM, help="task seeds >= this are held out")
    tr.add_argument("--eval-states", type=int, default=2000, help="held-out propose states scored at the end")
    tr.add_argument("--max-examples", type=int, default=0, help="subsample the training set (0: all)")
    tr.add_argument("--spec", action="append", help="embedded model size, key=value (TinyLlavaSpec fields)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=2, help="torch threads")
    tr.add_argument("--checkpoint-every", type=int, default=200,
                    help="steps between resume points in OUT/resume (a rerun with the same arguments continues)")
    tr.add_argument("--eval-every", type=int, default=200,
                    help="steps between held-out evaluations written to OUT/metrics.jsonl (at most 200 of the "
                         "--eval-states states; the last step scores them all); 0: at the end only")
    tr.add_argument("--kinds", default="propose,reflect",
                    help="example kinds to train on (comma-separated: propose, reflect)")
    tr.add_argument("--perception-weight", type=float, default=0.0,
                    help="weight of the colour-slot read-out loss (piece facts, must-precede pairs); 0: off")
    tr.add_argument("--readout-weight", type=float, default=0.0,
                    help="weight of the read-out loss at the colour list's words (facts and expert status); 0: off")
    tr.add_argument("--teacher-concepts", action="store_true",
                    help="board-concepts tower: make its tokens from each frame's true concepts (teacher forcing)")
    tr.add_argument("--concept-noise", type=float, default=0.0,
                    help="with --teacher-concepts: the chance of each reader mistake mixed into the true concepts")
    tr.add_argument("--tower-lr", type=float, help="the vision tower's own learning rate (default: --lr)")
    tr.add_argument("--quiet", action="store_true")
    _report_to_argument(tr)
    tr.set_defaults(func=_train_vlm)

    pt = sub.add_parser("pretrain-vision", help="pre-train a colour-slot vision tower on the perception labels "
                        "of collected frames (piece facts, must-precede pairs); writes a checkpoint for "
                        "train-vlm --init")
    pt.add_argument("--data", action="append", required=True, help="collect output dir(s) with piece_facts")
    pt.add_argument("--held-out-data", required=True, help="collect output dir of held-out boards, scored at the end")
    pt.add_argument("--out", required=True)
    pt.add_argument("--init", help="start from this checkpoint (with --spec vision=NAME its tower is replaced)")
    pt.add_argument("--spec", action="append", help="TinyLlavaSpec fields, key=value (e.g. vision=board-slots)")
    pt.add_argument("--grow", action="store_true", help="with --init and --spec vision=board-pairs: keep the "
                    "checkpoint's board-slots tower and add the pair statistics (their weights start at zero)")
    pt.add_argument("--steps", type=int, default=1500)
    pt.add_argument("--batch-size", type=int, default=32, help="states per step (goal and current frame each)")
    pt.add_argument("--lr", type=float, default=2e-3)
    pt.add_argument("--max-states", type=int, default=20000, help="training states drawn (their frames stay in memory)")
    pt.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    pt.add_argument("--states", type=int, default=1000, help="held-out states scored")
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--threads", type=int, default=2)
    pt.add_argument("--quiet", action="store_true")
    _report_to_argument(pt)
    pt.set_defaults(func=_pretrain_vision)

    ph = sub.add_parser("pretrain-heights", help="train a colour-slot tower's height reader (each colour's top in "
                        "the goal, which orders the goal) on rendered goals; grows the tower into board-heights")
    _goal_reader_arguments(ph, "a colour-slot VLM checkpoint (board-pairs, board-slots, ...)", 8,
                           "(goal, colour) cases per step")
    ph.set_defaults(func=_pretrain_heights)

    pc = sub.add_parser("pretrain-concepts", help="fit a board-heights tower's concept head (each colour's facts "
                        "from its slot token); grows the tower into board-concepts and scores what it reads")
    _collected_reader_arguments(pc, "a board-heights checkpoint (pretrain-heights)", 4000,
                                "training states the head is fitted on", "scored at the end")
    pc.set_defaults(func=_pretrain_concepts)

    pr = sub.add_parser("pretrain-relations", help="train a board-concepts tower's pair reader (which piece must "
                        "go in before which) on rendered goals")
    _goal_reader_arguments(pr, "a board-concepts checkpoint (pretrain-concepts)", 4,
                           "ordered pairs of colours per step")
    pr.set_defaults(func=_pretrain_relations)

    pu = sub.add_parser("pretrain-upright", help="train a board-concepts tower's upright reader (whether a piece "
                        "off its goal stands upright, from a crop around it) on collected frames")
    _collected_reader_arguments(pu, "a board-concepts checkpoint (one without the reader gets one)", 8000,
                                "training states whose pieces off the goal it sees", "scored each epoch")
    pu.add_argument("--epochs", type=int, default=6)
    pu.add_argument("--batch-size", type=int, default=64, help="pieces per step")
    pu.add_argument("--lr", type=float, default=2e-3)
    pu.add_argument("--channels", type=int, default=24, help="the reader's width")
    pu.add_argument("--crop", type=int, default=48, help="side of the crop around a piece, pixels")
    pu.add_argument("--quiet", action="store_true")
    _report_to_argument(pu)
    pu.set_defaults(func=_pretrain_upright)

    pt = sub.add_parser("pretrain-placed-tops", help="train a board-concepts tower's placed-top reader (the goal "
                        "top of each piece in its place, zero for the rest of the board's window) on collected "
                        "frames; the concepts' top is then read by it")
    _collected_reader_arguments(pt, "a board-concepts checkpoint (one without the reader gets a copy of its "
                                "height reader)", 8000, "training states whose current and goal frames it sees",
                                "scored before training and each epoch")
    pt.add_argument("--epochs", type=int, default=4)
    pt.add_argument("--batch-size", type=int, default=64, help="(frame, colour) cases per step")
    pt.add_argument("--lr", type=float, default=1e-3)
    pt.add_argument("--channels", type=int, default=0,
                    help="the reader's width (0: the height reader's, started as its copy without extra stages)")
    pt.add_argument("--extra-stages", type=int, default=0,
                    help="(conv, pool) stages beyond the height reader's three: a wider view, started afresh")
    pt.add_argument("--quiet", action="store_true")
    _report_to_argument(pt)
    pt.set_defaults(func=_pretrain_placed_tops)

    gp = sub.add_parser("graft-perception", help="a board-concepts checkpoint from the language model and concept "
                        "embedding of one (train-vlm --teacher-concepts) and the readers of another (pretrain-*)")
    gp.add_argument("--planner", required=True, help="board-concepts checkpoint trained on the true concepts")
    gp.add_argument("--perception", required=True, help="board-concepts checkpoint whose readers were trained")
    gp.add_argument("--out", required=True)
    gp.add_argument("--readers", default="", help="only these readers of --perception, the rest of the planner's "
                    "tower kept, e.g. upright (any of heights, concepts, relations, upright; default: every weight "
                    "but the planner side)")
    gp.set_defaults(func=_graft_perception)

    dp = sub.add_parser("deepen-planner", help="a checkpoint with more language-model layers, each starting as the "
                        "identity (it scores as before until train-vlm --init trains it)")
    dp.add_argument("--init", required=True, help="the checkpoint to deepen")
    dp.add_argument("--layers", type=int, required=True, help="how many decoder layers to add on top")
    dp.add_argument("--out", required=True)
    dp.set_defaults(func=_deepen_planner)

    ap = sub.add_parser("average-planners", help="a checkpoint whose language model and projector are the mean "
                        "of several checkpoints' (one architecture; a model soup of fine-tunes from one start), the "
                        "vision tower the first's")
    ap.add_argument("--init", action="append", required=True, help="a checkpoint (two or more; the first gives the "
                    "vision tower)")
    ap.add_argument("--out", required=True)
    ap.set_defaults(func=_average_planners)

    sr = sub.add_parser("set-readings", help="a board-concepts checkpoint read another way, its weights unchanged: "
                        "the pair reader's guesses made an order, readers that read each case mirrored too")
    sr.add_argument("--init", required=True, help="the board-concepts checkpoint")
    sr.add_argument("--out", required=True)
    sr.add_argument("--consistent-relations", choices=("yes", "no"), help="default: as it is")
    sr.add_argument("--mirrored-readers", help="comma-separated, of heights, relations, upright; none for none "
                    "(default: as it is)")
    sr.set_defaults(func=_set_readings)

    pv = sub.add_parser("probe-vlm", help="perception probes on a colour-slot checkpoint's frozen vision tower, "
                        "and the history-only baseline's next-action accuracy")
    pv.add_argument("--checkpoint", required=True)
    pv.add_argument("--train-data", action="append", required=True,
                    help="collect output dir(s) the history-only baseline is fitted on (the probes: the first)")
    pv.add_argument("--data", required=True, help="collect output dir of held-out boards the probes are scored on")
    pv.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    pv.add_argument("--train-states", type=int, default=3000)
    pv.add_argument("--states", type=int, default=2000)
    pv.add_argument("--threads", type=int, default=2)
    pv.set_defaults(func=_probe_vlm)

    ev_vlm = sub.add_parser("eval-vlm", help="next-action accuracy of a checkpoint against the expert")
    ev_vlm.add_argument("--checkpoint", required=True)
    ev_vlm.add_argument("--data", action="append", required=True)
    ev_vlm.add_argument("--states", type=int, default=2000)
    ev_vlm.add_argument("--kind", choices=("propose", "reflect"), default="propose")
    ev_vlm.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    ev_vlm.add_argument("--threads", type=int, default=2)
    ev_vlm.add_argument("--true-concepts", action="store_true",
                        help="board-concepts tower: score it on each frame's true concepts (perfect perception)")
    ev_vlm.add_argument("--true-readings", default="",
                        help="board-concepts tower: these readings true, the rest read, e.g. present,upright "
                             "(any of present, at_goal, held, upright, misplaced, top, relations)")
    ev_vlm.add_argument("--split-at", type=int, default=None,
                        help="also the figures of the first N states scored and of the rest (under parts), "
                             "e.g. --states 4000 --split-at 2000: the protocol's 2000 and every state after them")
    ev_vlm.add_argument("--quiet", action="store_true")
    ev_vlm.set_defaults(func=_eval_vlm)

    td = sub.add_parser("train-dynamics", help="train the diffusion dynamics model on collected transitions")
    td.add_argument("--data", action="append", required=True, help="collect-transitions output dir(s)")
    td.add_argument("--out", required=True, help="pipeline directory to write (save_pretrained, fp16)")
    td.add_argument("--init", help="start from this pipeline directory (default: build the embedded model; then "
                                   "the VAE is pre-trained first)")
    td.add_argument("--phase", default="both", choices=("unet", "decoder", "both", "vae"),
                    help="the paper's phases: unet (noise prediction), decoder (reconstruction), or both")
    td.add_argument("--vae-steps", type=int, default=800, help="VAE pre-training steps (embedded default only)")
    td.add_argument("--unet-steps", type=int, default=1500)
    td.add_argument("--decoder-steps", type=int, default=300)
    td.add_argument("--batch-size", type=int, default=16, help="UNet phase batch")
    td.add_argument("--vae-batch-size", type=int, default=8)
    td.add_argument("--decoder-batch-size", type=int, default=8)
    td.add_argument("--lr", type=float, default=5e-4, help="UNet (and text encoder) learning rate")
    td.add_argument("--vae-lr", type=float, default=1e-3)
    td.add_argument("--decoder-lr", type=float, default=1e-4)
    td.add_argument("--decoder-loss", choices=("l1", "mse"), default="l1")
    td.add_argument("--uncond-prob", type=float, default=0.05,
                    help="condition dropout for classifier-free guidance (action, both, image: this each)")
    td.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM, help="task seeds >= this are held out")
    td.add_argument("--eval-states", type=int, default=32, help="held-out transitions imagined at the end")
    td.add_argument("--max-transitions", type=int, default=0, help="subsample the training set (0: all)")
    td.add_argument("--spec", action="append", help="embedded model size, key=value (TinyDynamicsSpec fields)")
    td.add_argument("--num-inference-steps", type=int, default=20, help="sampling default written to the model")
    td.add_argument("--guidance-scale", type=float, default=3.0, help="action guidance default written to the model")
    td.add_argument("--image-guidance-scale", type=float, default=1.5, help="image guidance default")
    td.add_argument("--seed", type=int, default=0)
    td.add_argument("--threads", type=int, default=2, help="torch threads")
    td.add_argument("--checkpoint-every", type=int, default=200,
                    help="steps between resume points in OUT/resume (a rerun with the same arguments continues)")
    td.add_argument("--eval-every", type=int, default=250,
                    help="steps of a phase between its held-out losses in OUT/metrics.jsonl (0: before and after it)")
    td.add_argument("--quiet", action="store_true")
    _report_to_argument(td)
    td.set_defaults(func=_train_dynamics)

    ed = sub.add_parser("eval-dynamics", help="PSNR/SSIM of imagined vs simulated next frames on held-out boards")
    ed.add_argument("--checkpoint", required=True, help="pipeline directory")
    ed.add_argument("--data", action="append", required=True, help="collect-transitions output dir(s)")
    ed.add_argument("--states", type=int, default=200, help="held-out transitions (and chains) to imagine")
    ed.add_argument("--chain", type=int, default=0, help="also imagine runs of this many consecutive steps (e.g. 5)")
    ed.add_argument("--num-inference-steps", type=int, help="denoising steps (default: the model's)")
    ed.add_argument("--threshold", type=float, default=16, help="a pixel changes when a channel moves by more")
    ed.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM)
    ed.add_argument("--seed", type=int, default=0)
    ed.add_argument("--picture", help="write a PNG of examples (current | action | imagined | true) here")
    ed.add_argument("--pictures", type=int, default=8, help="rows in the picture")
    ed.add_argument("--out", help="also write the JSON result here")
    ed.add_argument("--threads", type=int, default=2)
    ed.add_argument("--quiet", action="store_true")
    ed.set_defaults(func=_eval_dynamics)

    pl = sub.add_parser("plot-training", help=f"training curves (loss raw and smoothed, learning rate, held-out "
                        f"metrics) of a training output directory or of a DAgger run's iterations, from their "
                        f"{METRICS_FILE}, as a PNG")
    pl.add_argument("run", help=f"a training output directory (with {METRICS_FILE}) or a DAgger run directory")
    pl.add_argument("--out", help="the PNG to write (default: RUN/training.png)")
    pl.set_defaults(func=_plot_training)
