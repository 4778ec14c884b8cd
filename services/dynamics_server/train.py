"""Training of the diffusion dynamics model (paper section 4.2 and appendix "Diffusion
Dynamics Model") on transitions from ``reflectvlm collect-transitions``.

The paper's two phases, both with the latent encoder frozen (so they are independent):

* **unet**: the UNet learns z_t -> z_{t+1} conditioned on the action text: the target
  latent (VAE sample of I_{t+1}, times the VAE scaling factor) is noised at a random
  timestep; the UNet sees it concatenated with the image latent of I_t (the VAE mode,
  unscaled, as InstructPix2Pix) and predicts the noise (MSE). Conditions are dropped
  as InstructPix2Pix trains for classifier-free guidance: with probability
  ``uncond_prob`` each the action only, both, or the image only.
* **decoder**: the VAE decoder adapts to our frames (L1 or MSE reconstruction of real
  frames from the frozen encoder's latents), so small pieces stay sharp.

The embedded default starts from nothing, so before those phases a **vae** phase
pre-trains the autoencoder (reconstruction + a small KL term) and sets the VAE's
scaling factor to 1 / std of its latents; the record says so. Its text encoder,
having nothing pretrained to keep, trains with the UNet (``train_text_encoder``);
from a real checkpoint (``init``) it stays frozen, as in the paper.

Every phase: AdamW, warmup then cosine, gradient norm 1.0, a held-out loss (boards
with seed >= 900) before and after on fixed noise, resume points every
``checkpoint_every`` steps (safetensors + JSON in ``OUT/resume``; a rerun with the
same arguments continues), and at the end a ``save_pretrained`` pipeline (fp16) with
``training_record.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from services.common.provenance import provenance
from services.common.resume import (
    OPTIMIZER_PREFIX,
    TrainingStopped,
    optimizer_tensors,
    read_resume_point,
    remove_resume_point,
    restore_optimizer,
    write_resume_point,
)
from services.common.training_log import ROWS_KEY, TrainingLog

from .data import HELD_OUT_FROM, FrameStore, Transition, load_transitions, split_by_board
from .model import DynamicsModel, SamplingConfig, TinyDynamicsSpec

PHASES = ("vae", "unet", "decoder")
PHASE_CHOICES = ("unet", "decoder", "both", "vae")
RESUME_DIR = "resume"
VAE_NOTE = ("pre-training of the autoencoder from scratch (L1 reconstruction + small KL), needed by the embedded "
            "default before the paper's phases; not one of them")


@dataclass
class DynamicsTrainConfig:
    data: list[str]
    out: str
    init: str | None = None  # a pipeline directory to start from; None builds the embedded default
    phase: str = "both"  # unet | decoder | both | vae; from scratch the vae phase runs first
    vae_steps: int = 800
    unet_steps: int = 1500
    decoder_steps: int = 300
    batch_size: int = 16  # unet phase
    vae_batch_size: int = 8
    decoder_batch_size: int = 8
    lr: float = 5e-4  # unet (and the text encoder when it trains)
    vae_lr: float = 1e-3
    decoder_lr: float = 1e-4
    warmup: float = 0.05
    weight_decay: float = 0.01
    kl_weight: float = 1e-4  # per latent element, against a mean L1 per pixel
    decoder_loss: str = "l1"  # l1 | mse
    uncond_prob: float = 0.05
    train_text_encoder: bool | None = None  # None: when built from scratch
    held_out_from: int = HELD_OUT_FROM
    eval_batches: int = 4
    eval_states: int = 32  # held-out transitions imagined at the end (PSNR/SSIM in the record)
    max_transitions: int = 0
    seed: int = 0
    threads: int = 2
    spec: dict = field(default_factory=dict)
    num_inference_steps: int = 20  # sampling defaults written to dynamics.json
    guidance_scale: float = 3.0
    image_guidance_scale: float = 1.5
    checkpoint_every: int = 200
    eval_every: int = 250  # steps of a phase between its held-out losses in metrics.jsonl (0: before and after only)
    frame_cache: int = 8192

    def __post_init__(self) -> None:
        if self.phase not in PHASE_CHOICES:
            raise ValueError(f"phase must be one of {', '.join(PHASE_CHOICES)}, got {self.phase!r}")
        if self.decoder_loss not in ("l1", "mse"):
            raise ValueError(f"decoder_loss must be l1 or mse, got {self.decoder_loss!r}")
        if not 0 <= self.uncond_prob <= 1 / 3:
            raise ValueError(f"uncond_prob must be in [0, 1/3], got {self.uncond_prob}")
        for name in ("vae_steps", "unet_steps", "decoder_steps", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def from_scratch(self) -> bool:
        return self.init is None

    def phases(self) -> list[str]:
        wanted = {"unet": ["unet"], "decoder": ["decoder"], "both": ["unet", "decoder"], "vae": ["vae"]}[self.phase]
        if self.from_scratch and "vae" not in wanted and self.vae_steps:
            wanted = ["vae", *wanted]
        return [p for p in PHASES if p in wanted and self.steps(p) > 0]

    def steps(self, phase: str) -> int:
        return getattr(self, f"{phase}_steps")

    def text_encoder_trains(self) -> bool:
        return self.from_scratch if self.train_text_encoder is None else self.train_text_encoder

    def fingerprint(self) -> str:
        """What a resume point must agree on (threads, spacing and cache may change)."""
        fields = {k: v for k, v in asdict(self).items() if k not in ("threads", "checkpoint_every", "frame_cache",
                                                                     "eval_every")}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- batches


class Batches:
    """Deterministic batches per (phase, step): a resumed run sees what the
    interrupted one would have. Frames come resized to the model's size."""

    def __init__(self, model: DynamicsModel, transitions: list[Transition], seed: int, cache: int):
        self.model = model
        self.transitions = transitions
        self.frames = sorted({str(tr.path(w)) for tr in transitions for w in ("image", "next_image")})
        self.seed = seed
        self.store = FrameStore(model.image_size, cache)

    def rng(self, phase: str, step: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, PHASES.index(phase), step])

    def generator(self, phase: str, step: int) -> torch.Generator:
        return torch.Generator().manual_seed(int(self.rng(phase, step).integers(0, 2**62)))

    def pixels(self, paths: Sequence[str]) -> torch.Tensor:
        """(B, 3, S, S) in [-1, 1]."""
        arrays = np.stack([self.store.get(p) for p in paths])
        return torch.from_numpy(arrays).permute(0, 3, 1, 2).float() / 127.5 - 1.0

    def frame_batch(self, phase: str, step: int, size: int) -> torch.Tensor:
        idx = self.rng(phase, step).choice(len(self.frames), size=size, replace=len(self.frames) < size)
        return self.pixels([self.frames[i] for i in idx])

    def transition_batch(self, phase: str, step: int, size: int) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        n = len(self.transitions)
        idx = self.rng(phase, step).choice(n, size=size, replace=n < size)
        chosen = [self.transitions[i] for i in idx]
        return (self.pixels([str(t.path("image")) for t in chosen]),
                self.pixels([str(t.path("next_image")) for t in chosen]), [t.action for t in chosen])


# --------------------------------------------------------------------------- losses


def _tokens(pipeline, texts: Sequence[str]) -> torch.Tensor:
    tok = pipeline.tokenizer
    return tok(list(texts), padding="max_length", max_length=tok.model_max_length, truncation=True,
               return_tensors="pt").input_ids


def vae_loss(pipeline, x: torch.Tensor, gen: torch.Generator, kl_weight: float) -> torch.Tensor:
    posterior = pipeline.vae.encode(x).latent_dist
    z = posterior.sample(generator=gen)
    rec = pipeline.vae.decode(z).sample
    kl = posterior.kl().mean() / z[0].numel()
    return F.l1_loss(rec, x) + kl_weight * kl


def decoder_loss(pipeline, x: torch.Tensor, gen: torch.Generator, kind: str) -> torch.Tensor:
    with torch.no_grad():
        z = pipeline.vae.encode(x).latent_dist.sample(generator=gen)
    rec = pipeline.vae.decode(z).sample
    return F.l1_loss(rec, x) if kind == "l1" else F.mse_loss(rec, x)


def unet_loss(pipeline, current: torch.Tensor, nxt: torch.Tensor, actions: Sequence[str], gen: torch.Generator,
              uncond_prob: float) -> torch.Tensor:
    vae, unet, scheduler = pipeline.vae, pipeline.unet, pipeline.scheduler
    batch = current.shape[0]
    with torch.no_grad():
        target = vae.encode(nxt).latent_dist.sample(generator=gen) * vae.config.scaling_factor
        image_latents = vae.encode(current).latent_dist.mode()
    noise = torch.randn(target.shape, generator=gen)
    timesteps = torch.randint(0, scheduler.config.num_train_timesteps, (batch,), generator=gen)
    noisy = scheduler.add_noise(target, noise, timesteps)
    embeds = pipeline.text_encoder(_tokens(pipeline, actions))[0]
    if uncond_prob > 0:  # InstructPix2Pix's conditioning dropout
        draw = torch.rand(batch, generator=gen)
        null = pipeline.text_encoder(_tokens(pipeline, [""]))[0]
        drop_text = (draw < 2 * uncond_prob).view(batch, 1, 1)
        embeds = torch.where(drop_text, null.expand_as(embeds), embeds)
        keep_image = 1.0 - ((draw >= uncond_prob) & (draw < 3 * uncond_prob)).float()
        image_latents = image_latents * keep_image.view(batch, 1, 1, 1)
    pred = unet(torch.cat([noisy, image_latents], dim=1), timesteps, encoder_hidden_states=embeds).sample
    kind = scheduler.config.prediction_type
    if kind == "epsilon":
        goal = noise
    elif kind == "v_prediction":
        goal = scheduler.get_velocity(target, noise, timesteps)
    elif kind == "sample":
        goal = target
    else:
        raise ValueError(f"unsupported prediction_type {kind!r} in the scheduler config")
    return F.mse_loss(pred, goal)


# --------------------------------------------------------------------------- phases


@dataclass
class Phase:
    name: str
    modules: list[torch.nn.Module]  # trained
    params: list[torch.nn.Parameter]
    lr: float
    batch_size: int
    loss: Callable[[int, torch.Generator, bool], torch.Tensor]  # (step, generator, held_out) -> loss


def _trainable(modules: Sequence[torch.nn.Module]) -> list[torch.nn.Parameter]:
    return [p for m in modules for p in m.parameters()]


def build_phases(config: DynamicsTrainConfig, model: DynamicsModel, train_batches: Batches,
                 held_batches: Batches | None) -> dict[str, Phase]:
    pipe = model.pipeline
    vae = pipe.vae

    def source(held_out: bool) -> Batches:
        return held_batches if held_out and held_batches is not None else train_batches

    def vae_step(step, gen, held_out):
        return vae_loss(pipe, source(held_out).frame_batch("vae", step, config.vae_batch_size), gen,
                        config.kl_weight)

    def decoder_step(step, gen, held_out):
        return decoder_loss(pipe, source(held_out).frame_batch("decoder", step, config.decoder_batch_size), gen,
                            config.decoder_loss)

    def unet_step(step, gen, held_out):
        current, nxt, actions = source(held_out).transition_batch("unet", step, config.batch_size)
        return unet_loss(pipe, current, nxt, actions, gen, 0.0 if held_out else config.uncond_prob)

    unet_modules = [pipe.unet] + ([pipe.text_encoder] if config.text_encoder_trains() else [])
    decoder_modules = [vae.decoder, vae.post_quant_conv]
    return {
        "vae": Phase("vae", [vae], _trainable([vae]), config.vae_lr, config.vae_batch_size, vae_step),
        "unet": Phase("unet", unet_modules, _trainable(unet_modules), config.lr, config.batch_size, unet_step),
        "decoder": Phase("decoder", decoder_modules, _trainable(decoder_modules), config.decoder_lr,
                         config.decoder_batch_size, decoder_step),
    }


def _set_training(pipeline, phase: Phase | None) -> None:
    for module in (pipeline.vae, pipeline.unet, pipeline.text_encoder):
        module.eval()
        module.requires_grad_(False)
    if phase is not None:
        for module in phase.modules:
            module.train()
            module.requires_grad_(True)


@torch.no_grad()
def held_out_loss(phase: Phase, batches: int) -> float:
    """Mean loss over ``batches`` fixed held-out batches (same noise every time)."""
    losses = [float(phase.loss(1_000_000 + i, torch.Generator().manual_seed(10_000 + i), True))
              for i in range(batches)]
    return float(np.mean(losses))


@torch.no_grad()
def latent_scale(model: DynamicsModel, batches: Batches, frames: int = 64) -> float:
    """1 / std of the VAE's latent samples over some training frames (the factor that
    makes diffusion latents unit-variance, as Stable Diffusion's 0.18215)."""
    model.pipeline.vae.eval()
    chunks = []
    for i in range(math.ceil(frames / 16)):
        x = batches.frame_batch("vae", 2_000_000 + i, 16)
        chunks.append(model.pipeline.vae.encode(x).latent_dist.sample(generator=torch.Generator().manual_seed(i)))
    std = float(torch.cat(chunks).std())
    return 1.0 / max(std, 1e-6)


def lr_lambda(total: int, warmup_fraction: float) -> Callable[[int], float]:
    warmup = max(1, int(warmup_fraction * total))

    def at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))

    return at


# --------------------------------------------------------------------------- resume points


def _module_tensors(pipeline) -> dict[str, torch.Tensor]:
    out = {}
    for name in ("vae", "unet", "text_encoder"):
        for key, value in getattr(pipeline, name).state_dict().items():
            out[f"{name}.{key}"] = value.detach().contiguous()
    return out


def _save_progress(resume: Path, config: DynamicsTrainConfig, pipeline, phase: str, step: int, optimizer,
                   scheduler, state: dict) -> None:
    """Weights of every component and the phase's optimizer moments as safetensors,
    the rest as JSON (services/common/resume.py)."""
    tensors = _module_tensors(pipeline)
    meta = {"fingerprint": config.fingerprint(), "phase": phase, "step": step, **state,
            "scaling_factor": float(pipeline.vae.config.scaling_factor)}
    if optimizer is not None:
        moments, meta["param_groups"] = optimizer_tensors(optimizer)
        tensors.update(moments)
        meta["scheduler"] = scheduler.state_dict()
    write_resume_point(resume, tensors, meta)


def _load_progress(resume: Path, config: DynamicsTrainConfig, pipeline) -> tuple[dict | None, dict]:
    """(progress JSON or None, optimizer tensors). A point written for another
    configuration is refused."""
    point = read_resume_point(resume, config.fingerprint())
    if point is None:
        return None, {}
    meta, tensors = point
    for name in ("vae", "unet", "text_encoder"):
        prefix = f"{name}."
        getattr(pipeline, name).load_state_dict({k[len(prefix):]: v for k, v in tensors.items()
                                                 if k.startswith(prefix)})
    pipeline.vae.register_to_config(scaling_factor=float(meta["scaling_factor"]))
    return meta, {k: v for k, v in tensors.items() if k.startswith(OPTIMIZER_PREFIX)}


def _restore_optimizer(optimizer, scheduler, meta: dict, tensors: dict) -> None:
    restore_optimizer(optimizer, tensors, meta["param_groups"])
    scheduler.load_state_dict(meta["scheduler"])


# --------------------------------------------------------------------------- top level


def build_start(config: DynamicsTrainConfig) -> DynamicsModel:
    if config.init:
        model = DynamicsModel.load(config.init, device="cpu")
        model.model_version = "training"
        return model
    return DynamicsModel.build(TinyDynamicsSpec.from_dict(config.spec), seed=config.seed,
                               num_inference_steps=config.num_inference_steps, guidance_scale=config.guidance_scale,
                               image_guidance_scale=config.image_guidance_scale)


def train(config: DynamicsTrainConfig, progress: bool = True, stop: threading.Event | None = None,
          report_to: Sequence[str] = ()) -> dict:
    """Train the phases not done yet (resuming the one a resume point is in), save the
    pipeline and its ``training_record.json``; returns the record. Once ``stop`` is set
    the current optimizer step finishes, a resume point is written and
    :class:`~services.common.resume.TrainingStopped` raised. Every step's loss and
    learning rate, each phase's held-out loss before and after, and the imagined
    held-out frames' scores go to ``OUT/metrics.jsonl`` and the reporters of
    ``report_to`` (:mod:`services.common.training_log`); steps count on across the
    phases (``phase_step`` within one)."""
    log = TrainingLog(config.out, "dynamics", report_to)
    torch.set_num_threads(config.threads)
    torch.set_flush_denormal(True)  # denormal activations made elementwise ops ~3x slower on CPU
    torch.manual_seed(config.seed)
    started = time.time()
    transitions = load_transitions(config.data)
    train_set, held_out = split_by_board(transitions, config.held_out_from)
    if config.max_transitions:
        rng = np.random.default_rng(config.seed)
        keep = sorted(rng.choice(len(train_set), min(config.max_transitions, len(train_set)), replace=False))
        train_set = [train_set[i] for i in keep]
    if not train_set:
        raise ValueError(f"no training transitions with task seed < {config.held_out_from} in {config.data}")

    model = build_start(config)
    pipe = model.pipeline
    train_batches = Batches(model, train_set, config.seed, config.frame_cache)
    held_batches = Batches(model, held_out, config.seed, min(config.frame_cache, 1024)) if held_out else None
    phases = build_phases(config, model, train_batches, held_batches)
    out = Path(config.out)
    resume = out / RESUME_DIR
    meta, opt_tensors = _load_progress(resume, config, pipe)
    done: dict[str, dict] = dict(meta.get("done", {})) if meta else {}
    elapsed = float(meta.get("elapsed_s", 0.0)) if meta else 0.0
    session_started = time.time()
    starts = np.cumsum([0] + [config.steps(p) for p in config.phases()]).tolist()  # of each phase, in all steps
    offsets, all_steps = dict(zip(config.phases(), starts, strict=False)), starts[-1]
    log.open(int(meta.get(ROWS_KEY, 0)) if meta else 0, all_steps, asdict(config))

    for name in config.phases():
        if name in done:
            continue
        phase = phases[name]
        total = config.steps(name)
        offset = offsets[name]
        _set_training(pipe, phase)
        optimizer = torch.optim.AdamW(phase.params, lr=phase.lr, weight_decay=config.weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(total, config.warmup))
        first, losses, before = 0, [], None
        if meta and meta.get("phase") == name and meta.get("step", 0) > 0:
            _restore_optimizer(optimizer, scheduler, meta, opt_tensors)
            first, losses, before = int(meta["step"]), list(meta["losses"]), meta.get("held_out_before")
        if stop is not None and stop.is_set():  # between phases: the point there is (if any) stays
            log.close()
            raise TrainingStopped(first, total, resume, phase=name)
        if before is None and held_batches is not None:
            before = held_out_loss(phase, config.eval_batches)
            log.eval(offset, {"held_out_loss": before}, phase=name, phase_step=0)
        phase_started = time.time()
        bar = tqdm(range(first, total), desc=f"train-dynamics {name}", unit="step", disable=not progress,
                   initial=first, total=total)
        for step in bar:
            loss = phase.loss(step, train_batches.generator(name, step), False)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(phase.params, 1.0)
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            losses.append(float(loss.detach()))
            log.step(offset + step + 1, losses[-1], lr, phase=name, phase_step=step + 1)
            if (held_batches is not None and config.eval_every and (step + 1) % config.eval_every == 0
                    and step + 1 < total):  # the fixed held-out batches: no training randomness is drawn
                log.eval(offset + step + 1, {"held_out_loss": held_out_loss(phase, config.eval_batches)},
                         phase=name, phase_step=step + 1)
            if step % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
            stopping = stop is not None and stop.is_set()
            if stopping or (config.checkpoint_every and (step + 1) % config.checkpoint_every == 0
                            and step + 1 < total):
                _save_progress(resume, config, pipe, name, step + 1, optimizer, scheduler,
                               {"losses": losses, "held_out_before": before, "done": done,
                                "elapsed_s": elapsed + time.time() - session_started, ROWS_KEY: log.rows})
            if stopping:
                bar.close()
                log.close()
                _set_training(pipe, None)
                raise TrainingStopped(step + 1, total, resume, phase=name)
        bar.close()
        _set_training(pipe, None)
        summary = {
            "steps": total,
            "batch_size": phase.batch_size,
            "lr": phase.lr,
            "first_loss": float(np.mean(losses[:10])) if losses else None,
            "final_loss": float(np.mean(losses[-50:])) if losses else None,
            "held_out_before": before,
            "held_out_after": held_out_loss(phase, config.eval_batches) if held_batches is not None else None,
            "seconds": round(time.time() - phase_started, 1),
            "trained": sorted({type(m).__name__ for m in phase.modules}),
        }
        if summary["held_out_after"] is not None:
            log.eval(offset + total, {"held_out_loss": summary["held_out_after"]}, phase=name, phase_step=total)
        if name == "vae":
            pipe.vae.register_to_config(scaling_factor=latent_scale(model, train_batches))
            summary["scaling_factor"] = float(pipe.vae.config.scaling_factor)
            summary["note"] = VAE_NOTE
        done[name] = summary
        _save_progress(resume, config, pipe, "done", 0, None, None,
                       {"losses": [], "done": done, "elapsed_s": elapsed + time.time() - session_started,
                        ROWS_KEY: log.rows})
    train_seconds = elapsed + time.time() - session_started

    out.mkdir(parents=True, exist_ok=True)
    model.sampling = SamplingConfig(
        image_size=model.image_size,
        num_inference_steps=model.sampling.num_inference_steps if config.init else config.num_inference_steps,
        guidance_scale=model.sampling.guidance_scale if config.init else config.guidance_scale,
        image_guidance_scale=model.sampling.image_guidance_scale if config.init else config.image_guidance_scale,
        extra={**model.sampling.extra, "trained_phases": list(done)},
    )
    model.save(out)
    saved = DynamicsModel.load(out)  # evaluate what was saved (fp16 weights)
    imagined = None
    if held_out and config.eval_states:
        from .evaluate import evaluate_transitions

        imagined = evaluate_transitions(saved, held_out[: config.eval_states], progress=progress)
        log.eval(all_steps, {"imagined": imagined["imagined"], "nothing_changes": imagined["baseline_nothing_changes"]})
    log.close()
    record = {
        "config": asdict(config),
        "data": {"train_transitions": len(train_set), "held_out_transitions": len(held_out),
                 "train_boards": len({t.task for t in train_set}),
                 "held_out_boards": sorted({t.task for t in held_out})[:3] + (["..."] if held_out else []),
                 "by_p": {str(k): v for k, v in sorted(Counter(t.p for t in train_set).items())},
                 "executed_fraction": round(float(np.mean([t.executed for t in train_set])), 4)},
        "from_scratch": config.from_scratch,
        "text_encoder_trained": config.text_encoder_trains(),
        "phases": done,
        "image_size": {"io": "any (224 from the simulator)", "internal": saved.image_size},
        "sampling": {k: v for k, v in asdict(saved.sampling).items() if k != "extra"},
        "held_out_imagined": imagined,
        "train_seconds": round(train_seconds, 1),
        "wall_seconds": round(time.time() - started, 1),
        "model_version": saved.model_version,
        **provenance(),  # git_commit, libraries, machine
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out / "training_record.json").write_text(json.dumps(record, indent=2) + "\n")
    remove_resume_point(resume)
    return record


__all__ = ["DynamicsTrainConfig", "PHASES", "PHASE_CHOICES", "decoder_loss", "train", "unet_loss", "vae_loss"]
