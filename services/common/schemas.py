"""Wire models (JSON over HTTP), following DESIGN.md section 3.

Their one home is the client package ``reflectvlm_client`` (``clients/python``, which
installs alone: ``pip install ./clients/python``); this module re-exports it, so the
servers and every client validate and document the same models. Field names are part
of the public contract: add fields freely, rename none (in
``clients/python/src/reflectvlm_client/schemas.py``).

On import it installs the checks that need this project's tables
(:func:`reflectvlm_client.schemas.install_server_rules`): colours against the action
grammar's palette, ``TaskSpec.generator_version`` against the versions the task
generator supports (listed in the OpenAPI schema), with the messages the services
answer in their 422s.
"""

from __future__ import annotations

from reflectvlm_client import schemas as _wire
from reflectvlm_client.schemas import *  # noqa: F403 - the wire models, re-exported
from reflectvlm_client.schemas import __all__ as _wire_names

# The simulator's own limits, from their one home (leaf modules: no import cycle).
from services.sim_worker.assembly.state import MAX_SEED as _STATE_MAX_SEED
from services.sim_worker.assembly.versions import GENERATOR_VERSION as _GENERATOR_VERSION
from services.sim_worker.assembly.versions import SUPPORTED_GENERATOR_VERSIONS

from .actions import COLORS

_wire.install_server_rules(colors=COLORS, generator_versions=SUPPORTED_GENERATOR_VERSIONS)
if (_wire.GENERATOR_VERSION, _wire.MAX_SEED) != (_GENERATOR_VERSION, _STATE_MAX_SEED):
    raise RuntimeError(
        f"the installed reflectvlm_client ({_wire.__file__}) asks for generator_version {_wire.GENERATOR_VERSION} "
        f"and bounds seeds at {_wire.MAX_SEED}; this simulator builds version {_GENERATOR_VERSION} and carries seeds "
        f"up to {_STATE_MAX_SEED}: reinstall the client package of this checkout (pip install -e ./clients/python)")

__all__ = list(_wire_names)
