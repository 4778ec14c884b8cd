"""A planner's services, built in one place for every caller (``reflectvlm eval``, the
API, DAgger's evaluation and rollout workers, ``reflectvlm collect``): for each role
(sim, policy, dynamics) an HTTP client where URLs are given, else the in-process object
(the simulator, a VLM or dynamics checkpoint) where the caller allows one; each built on
first use, shared by the threads of one process, and closed together."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .clients import DynamicsClient, HttpDynamicsClient, HttpPolicyClient, HttpSimClient, PolicyClient, SimClient

logger = logging.getLogger(__name__)

ROLES = ("sim", "policy", "dynamics")


class RoleUnavailable(RuntimeError):
    """A role was asked for that has no URL and may not be built in process."""


@dataclass(frozen=True)
class RoleSources:
    """Where each role comes from. A role with URLs is an HTTP client over them (round
    robin); one without is built in process when ``in_process`` names it, else absent."""

    sim_urls: tuple[str, ...] = ()
    vlm_urls: tuple[str, ...] = ()
    dynamics_urls: tuple[str, ...] = ()
    in_process: frozenset[str] = frozenset(ROLES)
    checkpoint: str | None = None  # the in-process VLM (None: the VLM server settings' checkpoint)
    dynamics_checkpoint: str | None = None  # the in-process dynamics model (None: the dynamics server settings')
    torch_threads: int | None = None  # set before an in-process model loads (None: leave torch's)
    sim_cache_size: int | None = None  # compiled scenes the in-process simulator keeps (None: its default)
    sim_image_size: int | None = None  # the in-process simulator's default frame side (None: its default)
    call_options: Mapping[str, Any] = field(default_factory=dict)  # HTTP timeout, retries, token, metrics

    def __post_init__(self) -> None:
        for name in ("sim_urls", "vlm_urls", "dynamics_urls"):
            object.__setattr__(self, name, tuple(getattr(self, name) or ()))
        unknown = set(self.in_process) - set(ROLES)
        if unknown:
            raise ValueError(f"in_process names roles among {', '.join(ROLES)}, got {sorted(unknown)}")
        object.__setattr__(self, "in_process", frozenset(self.in_process))

    def urls(self, role: str) -> tuple[str, ...]:
        return {"sim": self.sim_urls, "policy": self.vlm_urls, "dynamics": self.dynamics_urls}[role]

    def available(self, role: str) -> bool:
        return bool(self.urls(role)) or role in self.in_process


class Roles:
    """The role objects of one process. Objects passed in (tests, callers that hold
    their own) are used as they are and not closed here."""

    def __init__(self, sources: RoleSources, sim: SimClient | None = None, policy: PolicyClient | None = None,
                 dynamics: DynamicsClient | None = None) -> None:
        self.sources = sources
        self._given = {role: obj for role, obj in (("sim", sim), ("policy", policy), ("dynamics", dynamics))
                       if obj is not None}
        self._built: dict[str, Any] = {}
        self._policy_key: tuple[str | None, str | None] | None = None
        self._lock = threading.Lock()  # episode threads ask at once; a model loads once

    def available(self, role: str) -> bool:
        return role in self._given or self.sources.available(role)

    def sim(self) -> SimClient:
        return self._get("sim", self._new_sim)

    def policy(self, checkpoint: str | None = None, version: str | None = None) -> PolicyClient:
        """The VLM. In process: ``checkpoint`` (default: the sources'), loaded once and
        again only when another checkpoint or version is asked for (the last let go first)."""
        if "policy" in self._given or self.sources.vlm_urls:
            return self._get("policy", self._new_policy)
        key = (checkpoint or self.sources.checkpoint, version)
        with self._lock:
            if self._policy_key != key:
                self._close_one(self._built.pop("policy", None))
                self._policy_key = None
                self._built["policy"] = self._new_policy(key[0])
                self._policy_key = key
            return self._built["policy"]

    def dynamics(self) -> DynamicsClient:
        return self._get("dynamics", self._new_dynamics)

    def planner_roles(self, needs: Iterable[str]) -> dict[str, Any]:
        """Keyword arguments of :func:`orchestrator.planners.create_planner`: each role a
        planner needs, ``None`` for the others."""
        needs = set(needs)
        return {role: getattr(self, role)() if role in needs else None for role in ROLES}

    def close(self) -> None:
        with self._lock:
            built, self._built, self._policy_key = self._built, {}, None
        for obj in built.values():
            self._close_one(obj)

    # --- building

    def _get(self, role: str, build) -> Any:
        if role in self._given:
            return self._given[role]
        with self._lock:
            if role not in self._built:
                self._built[role] = build()
            return self._built[role]

    def _unavailable(self, role: str, what: str) -> RoleUnavailable:
        return RoleUnavailable(f"no {role} role: expected {what} URL(s), and this process builds no {role} in process")

    def _new_sim(self) -> SimClient:
        s = self.sources
        if s.sim_urls:
            return HttpSimClient(list(s.sim_urls), **s.call_options)
        if "sim" not in s.in_process:
            raise self._unavailable("sim", "sim worker")
        from services.sim_worker.simulator import Simulator

        options: dict[str, Any] = {}
        if s.sim_cache_size is not None:
            options["cache_size"] = s.sim_cache_size
        if s.sim_image_size is not None:
            options["default_image_size"] = (s.sim_image_size, s.sim_image_size)
        return Simulator(**options)

    def _new_policy(self, checkpoint: str | None = None) -> PolicyClient:
        s = self.sources
        if s.vlm_urls:
            return HttpPolicyClient(list(s.vlm_urls), **s.call_options)
        if "policy" not in s.in_process:
            raise self._unavailable("policy", "vlm_server")
        from services.vlm_server.service import LocalPolicy

        self._set_threads()
        path = checkpoint or default_checkpoint()
        logger.info("loading the VLM from %s", path)
        return LocalPolicy.load(path)

    def _new_dynamics(self) -> DynamicsClient:
        s = self.sources
        if s.dynamics_urls:
            return HttpDynamicsClient(list(s.dynamics_urls), **s.call_options)
        if "dynamics" not in s.in_process:
            raise self._unavailable("dynamics", "dynamics_server")
        from services.common.settings import DynamicsServerSettings, load_settings
        from services.dynamics_server.service import LocalDynamics

        self._set_threads()
        return LocalDynamics.from_settings(load_settings(DynamicsServerSettings), s.dynamics_checkpoint)

    def _set_threads(self) -> None:
        if self.sources.torch_threads is not None:
            import torch

            torch.set_num_threads(self.sources.torch_threads)

    @staticmethod
    def _close_one(obj: Any) -> None:
        close = getattr(obj, "close", None)
        if close is not None:
            try:
                close()
            except Exception:  # closing is best effort
                logger.debug("closing %r failed", obj, exc_info=True)


def default_checkpoint() -> str:
    """The VLM checkpoint the VLM server's settings name (``REFLECTVLM_VLM_CHECKPOINT``)."""
    from services.common.settings import VLMServerSettings, load_settings

    return str(load_settings(VLMServerSettings).checkpoint_path())
