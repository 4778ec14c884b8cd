"""Training of the tiny dynamics model on a few synthetic transitions: the phases
(VAE pre-training, UNet, decoder) lower their held-out losses, write a pipeline
checkpoint with its record, and an interrupted run (a crash, a stop) resumes from its
last resume point to the same weights as an uninterrupted one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator.cli import main
from services.common.resume import TrainingStopped
from services.common.training_log import read_metrics
from services.dynamics_server import train as train_module
from services.dynamics_server.data import load_transitions, split_by_board
from services.dynamics_server.model import DynamicsModel
from services.dynamics_server.train import DynamicsTrainConfig, train
from tests.helpers import StopAfter

from .conftest import TINY_DICT, scene


def config(data, out, **over) -> DynamicsTrainConfig:
    values = dict(data=[str(data)], out=str(out), vae_steps=30, unet_steps=30, decoder_steps=10, batch_size=4,
                  vae_batch_size=4, decoder_batch_size=4, lr=2e-3, vae_lr=3e-3, decoder_lr=1e-3, eval_batches=2,
                  eval_states=2, threads=1, spec=TINY_DICT, num_inference_steps=2, checkpoint_every=7)
    values.update(over)
    return DynamicsTrainConfig(**values)


def test_data_split_by_board(transitions_dir) -> None:
    transitions = load_transitions(transitions_dir)
    train_set, held = split_by_board(transitions)
    assert len(transitions) == 9 and {t.task for t in held} == {900} and {t.task for t in train_set} == {1, 2}
    assert all(t.path("image").exists() and t.path("next_image").exists() for t in transitions)


def test_training_lowers_the_losses_and_writes_a_record(transitions_dir, tmp_path) -> None:
    record = train(config(transitions_dir, tmp_path / "model"), progress=False)
    phases = record["phases"]
    assert list(phases) == ["vae", "unet", "decoder"]
    for name, phase in phases.items():
        assert phase["held_out_after"] < phase["held_out_before"], (name, phase)
    assert phases["vae"]["note"].startswith("pre-training") and phases["vae"]["scaling_factor"] > 0
    assert record["from_scratch"] and record["text_encoder_trained"]
    assert record["data"]["train_transitions"] == 6 and record["data"]["held_out_transitions"] == 3
    assert record["held_out_imagined"]["imagined"]["states"] == 2
    saved = json.loads((tmp_path / "model" / "training_record.json").read_text())
    assert saved["model_version"] == record["model_version"] and saved["config"]["phase"] == "both"
    assert saved["libraries"]["diffusers"] and saved["machine"]["torch_cpu_capability"]
    assert not (tmp_path / "model" / "resume").exists()
    # the curves: steps count on across the phases, each phase's held-out loss before and after it
    rows = read_metrics(tmp_path / "model" / "metrics.jsonl")
    assert rows[0]["event"] == "start" and rows[0]["trainer"] == "dynamics" and rows[0]["total_steps"] == 70
    steps = [r for r in rows if "loss" in r]
    assert [r["step"] for r in steps] == list(range(1, 71))
    assert [(r["phase"], r["phase_step"]) for r in steps[29:31]] == [("vae", 30), ("unet", 1)]
    assert [r["lr"] for r in steps if r["phase"] == "unet"][-1] < 2e-3  # cosine: the last step's below the peak
    for name, phase in phases.items():
        held = [r for r in rows if r.get("phase") == name and "eval" in r]
        assert [r["eval"]["held_out_loss"] for r in held] == pytest.approx(
            [phase["held_out_before"], phase["held_out_after"]]), name
        assert np.mean([r["loss"] for r in steps if r["phase"] == name][-50:]) == pytest.approx(phase["final_loss"])
    (imagined,) = [r for r in rows if "imagined" in r.get("eval", {})]
    assert imagined["step"] == 70 and imagined["eval"]["imagined"]["psnr"] == pytest.approx(
        record["held_out_imagined"]["imagined"]["psnr"])
    model = DynamicsModel.load(tmp_path / "model")
    assert model.pipeline.vae.config.scaling_factor == pytest.approx(phases["vae"]["scaling_factor"])
    assert model.imagine([scene(5, 5)], ["pick up red"], 2)[0].shape == (48, 48, 3)

    # a second run from the checkpoint: only the paper's phases, the text encoder frozen
    again = train(config(transitions_dir, tmp_path / "tuned", init=str(tmp_path / "model"), phase="unet",
                         unet_steps=4), progress=False)
    assert list(again["phases"]) == ["unet"] and not again["text_encoder_trained"]


def test_an_interrupted_run_resumes_to_the_same_weights(transitions_dir, tmp_path, monkeypatch) -> None:
    small = dict(vae_steps=8, unet_steps=16, decoder_steps=4, eval_states=0, checkpoint_every=5)
    reference = tmp_path / "reference"
    train(config(transitions_dir, reference, **small), progress=False)

    calls = {"n": 0}
    real = train_module.unet_loss

    def crashing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 2 + 12:  # 2 held-out batches, then 12 training steps: the resume point at step 10
            raise KeyboardInterrupt("simulated crash")
        return real(*args, **kwargs)

    out = tmp_path / "resumed"
    monkeypatch.setattr(train_module, "unet_loss", crashing)
    with pytest.raises(KeyboardInterrupt):
        train(config(transitions_dir, out, **small), progress=False)
    progress = json.loads((out / "resume" / "progress.json").read_text())
    assert (progress["phase"], progress["step"]) == ("unet", 10) and list(progress["done"]) == ["vae"]
    monkeypatch.setattr(train_module, "unet_loss", real)
    with pytest.raises(ValueError, match="another training configuration"):
        train(config(transitions_dir, out, **{**small, "lr": 1e-3}), progress=False)
    # resumed, then stopped (the CLI's Ctrl-C) after UNet step 13, between resume points: a point there
    with pytest.raises(TrainingStopped) as stop:
        train(config(transitions_dir, out, **small), progress=False, stop=StopAfter(1 + 3))  # phase start, 3 steps
    assert (stop.value.phase, stop.value.step, stop.value.total) == ("unet", 13, 16)
    progress = json.loads((out / "resume" / "progress.json").read_text())
    assert (progress["phase"], progress["step"]) == ("unet", 13) and not (out / "training_record.json").exists()
    record = train(config(transitions_dir, out, **small), progress=False)
    assert record["phases"]["unet"]["steps"] == 16
    # crashed after UNet step 12 (its row dropped: after the point at 10), stopped after 13: every step once,
    # with the uninterrupted run's losses; each phase's held-out loss before and after once
    resumed, straight = (read_metrics(path / "metrics.jsonl") for path in (out, reference))
    assert [r["step"] for r in resumed if "loss" in r] == [r["step"] for r in straight if "loss" in r] == list(
        range(1, 29))
    assert [r["loss"] for r in resumed if "loss" in r] == pytest.approx([r["loss"] for r in straight if "loss" in r],
                                                                         rel=1e-4)
    assert [(r["phase"], r["phase_step"]) for r in resumed if "eval" in r] == [
        ("vae", 0), ("vae", 8), ("unet", 0), ("unet", 16), ("decoder", 0), ("decoder", 4)]
    assert [r["from_step"] for r in resumed if r.get("event") == "resume"] == [8 + 10, 8 + 13]

    image = scene(8, 20)
    a = DynamicsModel.load(reference).imagine([image], ["pick up red"], 2, seed=5)[0]
    b = DynamicsModel.load(out).imagine([image], ["pick up red"], 2, seed=5)[0]
    assert np.array_equal(a, b)


def test_held_out_losses_every_k_steps_leave_the_training_as_it_was(transitions_dir, tmp_path) -> None:
    small = dict(vae_steps=8, unet_steps=16, decoder_steps=4, eval_states=0, checkpoint_every=0)
    train(config(transitions_dir, tmp_path / "plain", eval_every=0, **small), progress=False)
    train(config(transitions_dir, tmp_path / "watched", eval_every=5, **small), progress=False)
    plain, watched = (read_metrics(tmp_path / name / "metrics.jsonl") for name in ("plain", "watched"))
    assert [(r["phase"], r["phase_step"]) for r in watched if "eval" in r] == [
        ("vae", 0), ("vae", 5), ("vae", 8), ("unet", 0), ("unet", 5), ("unet", 10), ("unet", 15), ("unet", 16),
        ("decoder", 0), ("decoder", 4)]
    assert [r["step"] for r in watched if r.get("phase_step") == 5 and "eval" in r] == [5, 8 + 5]
    assert all(r["eval"]["held_out_loss"] > 0 for r in watched if "eval" in r)
    assert [r["loss"] for r in watched if "loss" in r] == pytest.approx([r["loss"] for r in plain if "loss" in r],
                                                                         rel=1e-4)
    image = scene(8, 20)
    a, b = (DynamicsModel.load(tmp_path / name).imagine([image], ["pick up red"], 2, seed=5)[0]
            for name in ("plain", "watched"))
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
    with pytest.raises(ValueError, match="eval_every must be >= 0, got -1"):
        config(transitions_dir, tmp_path / "bad", eval_every=-1)


def test_cli_train_and_eval(transitions_dir, tmp_path, capsys) -> None:
    out = tmp_path / "cli-model"
    spec = ["--spec", "image_size=32", "--spec", "vae_channels=8,16", "--spec", "unet_channels=16,32",
            "--spec", "norm_groups=8", "--spec", "text_hidden=32", "--spec", "text_layers=1"]
    assert main(["train-dynamics", "--data", str(transitions_dir), "--out", str(out), "--vae-steps", "2",
                 "--unet-steps", "2", "--decoder-steps", "2", "--batch-size", "2", "--eval-states", "0",
                 "--num-inference-steps", "2", "--threads", "1", "--quiet", *spec]) == 0
    assert (out / "model_index.json").exists() and (out / "training_record.json").exists()
    capsys.readouterr()
    picture = tmp_path / "docs" / "dyn.png"
    assert main(["eval-dynamics", "--checkpoint", str(out), "--data", str(transitions_dir), "--states", "2",
                 "--chain", "2", "--picture", str(picture), "--pictures", "2", "--out", str(tmp_path / "r.json"),
                 "--threads", "1", "--quiet"]) == 0
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["imagined"]["states"] == 2 and result["baseline_nothing_changes"]["changed_states"] == 2
    assert result["baseline_nothing_changes"]["changed_psnr"] < 30
    assert [s["step"] for s in result["chain"]["by_step"]] == [1, 2] and result["chain"]["runs"] == 2
    assert picture.exists() and result["picture"] == str(picture)
    assert "| one step, imagined | 2 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train-dynamics", "--data", str(transitions_dir), "--out", str(out), "--phase", "all"])
    assert "invalid choice: 'all'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="expected a transitions index"):
        main(["train-dynamics", "--data", str(tmp_path / "nothing"), "--out", str(out)])
