"""A light client of the ReflectVLM services: typed calls to the sim worker, the VLM
server, the dynamics server and the orchestrator API, and their wire models. Needs
only ``httpx`` and ``pydantic``.

    from reflectvlm_client import SimWorkerClient, TaskSpec

    with SimWorkerClient("http://127.0.0.1:8001") as sim:
        first = sim.reset(TaskSpec(seed=1000005), init_seed=0)
        after = sim.step(TaskSpec(seed=1000005), first.state, "pick up " + first.colors[0])
"""

from __future__ import annotations

from importlib import metadata

from . import schemas
from .clients import (
    FINISHED,
    DynamicsServerClient,
    OrchestratorClient,
    ServiceClient,
    SimWorkerClient,
    VLMServerClient,
)
from .schemas import *  # noqa: F403 - every wire model at the top level
from .transport import (
    MAX_RETRY_AFTER_S,
    RETRY_STATUSES,
    CallObserver,
    JsonClient,
    ServiceError,
    bearer_headers,
    retry_after,
)

try:
    __version__ = metadata.version("reflectvlm-client")
except metadata.PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "FINISHED",
    "MAX_RETRY_AFTER_S",
    "RETRY_STATUSES",
    "CallObserver",
    "DynamicsServerClient",
    "JsonClient",
    "OrchestratorClient",
    "ServiceClient",
    "ServiceError",
    "SimWorkerClient",
    "VLMServerClient",
    "__version__",
    "bearer_headers",
    "retry_after",
    "schemas",
    *schemas.__all__,
]
