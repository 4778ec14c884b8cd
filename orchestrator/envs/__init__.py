"""Gymnasium environments of the project, registered on import::

    import gymnasium
    import orchestrator.envs  # registers reflectvlm/Assembly-v0

    env = gymnasium.make("reflectvlm/Assembly-v0")                                # in-process simulator
    env = gymnasium.make("reflectvlm/Assembly-v0", sim="http://127.0.0.1:8001")   # a sim worker

The environment itself is :class:`orchestrator.envs.assembly.AssemblyEnv` (imported
only when made, so importing this package stays cheap: no MuJoCo, no torch).
"""

from __future__ import annotations

import gymnasium

ASSEMBLY_ENV_ID = "reflectvlm/Assembly-v0"

if ASSEMBLY_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ASSEMBLY_ENV_ID, entry_point="orchestrator.envs.assembly:AssemblyEnv")

__all__ = ["ASSEMBLY_ENV_ID"]
