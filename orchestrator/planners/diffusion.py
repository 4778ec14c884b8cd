"""``reflect-diffusion``: Algorithm 2 with the diffusion dynamics model as the
imagination (paper section 4.3): from the current image, the VLM proposes an action
on each imagined image and the dynamics model imagines the image after it, H times;
then the VLM reflects on the last imagined image with the plan.

The imagined images are deterministic per (planner seed, episode task, init seed,
step, imagined step): the same episode imagines the same futures whatever ran before.
"""

from __future__ import annotations

import hashlib
from typing import Any

from services.common.schemas import ImagineRequest

from ..clients import DynamicsClient, PolicyClient
from .base import Observation, register
from .vlm import DEFAULT_HORIZON, DEFAULT_REFLECT_ROUNDS, Imagination, Imagined, ReflectivePlanner

SEED_MODULUS = 2**31


def imagination_seed(seed: int, task_seed: int, init_seed: int, step: int, imagined_step: int) -> int:
    """A sampling seed per (planner seed, task, init seed, episode step, imagined step)."""
    key = f"{seed}:{task_seed}:{init_seed}:{step}:{imagined_step}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "big") % SEED_MODULUS


class DiffusionImagination(Imagination):
    """Imagines with the dynamics model: each advance imagines the image after the
    action from the current imagined image (``handle`` counts the imagined steps)."""

    component = "imagination"

    def __init__(self, dynamics: DynamicsClient, seed: int = 0, num_inference_steps: int | None = None):
        self.dynamics = dynamics
        self.seed = seed
        self.num_inference_steps = num_inference_steps
        self._version: str | None = None

    def start(self, obs: Observation) -> Imagined:
        return Imagined(obs.image, 0, refused=list(obs.refused))  # what later images refuse it cannot tell

    def advance(self, obs: Observation, now: Imagined, action: str) -> Imagined:
        k = int(now.handle)
        answer = self.dynamics.imagine(ImagineRequest(
            image=now.image,
            action=action,
            num_inference_steps=self.num_inference_steps,
            seed=imagination_seed(self.seed, obs.task.seed, obs.init_seed, obs.step, k),
        ))
        self._version = answer.model_version
        return Imagined(answer.image, k + 1)  # the model cannot tell success: the plan runs H steps

    def model_versions(self) -> dict[str, str]:
        return {"dynamics": self._version} if self._version else {}


@register("reflect-diffusion")
class ReflectDiffusionPlanner(ReflectivePlanner):
    """Reflection on the future the diffusion dynamics model imagines for the VLM's own plan."""

    needs = frozenset({"policy", "dynamics"})

    def __init__(self, policy: PolicyClient, dynamics: DynamicsClient | None = None, horizon: int = DEFAULT_HORIZON,
                 seed: int = 0, num_inference_steps: int | None = None,
                 reflect_rounds: int = DEFAULT_REFLECT_ROUNDS, avoid_refused: bool = False, **_: Any):
        if dynamics is None:  # say what is missing rather than fail on the first imagined step
            raise ValueError("mode 'reflect-diffusion' needs the dynamics role: an HttpDynamicsClient of a "
                             "running dynamics_server (`reflectvlm serve dynamics-server`; the API: "
                             "REFLECTVLM_ORCH_DYNAMICS_URL) or a LocalDynamics")
        super().__init__(policy, DiffusionImagination(dynamics, seed, num_inference_steps), horizon, reflect_rounds,
                         avoid_refused)


__all__ = ["DiffusionImagination", "ReflectDiffusionPlanner", "imagination_seed"]
