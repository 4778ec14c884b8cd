"""The task generator's versions, the one place that says which exist.

A module of its own that imports nothing, so the wire schema
(``services.common.schemas.TaskSpec``) can refuse an unsupported ``generator_version``
up front without importing the generator (which imports ``services.common``).
:mod:`.generator` re-exports both names.
"""

from __future__ import annotations

GENERATOR_VERSION: int = 1
"""The version ``generate_board`` builds unless told otherwise (and a TaskSpec's default)."""

SUPPORTED_GENERATOR_VERSIONS: tuple[int, ...] = (GENERATOR_VERSION,)
"""Every version ``generate_board`` can build; a task asking for another is refused."""

__all__ = ["GENERATOR_VERSION", "SUPPORTED_GENERATOR_VERSIONS"]
