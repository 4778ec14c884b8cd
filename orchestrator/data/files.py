"""The files the orchestrator writes: JSON that readers see whole or not at all, and
frames as the PNG bytes the simulator sent."""

from __future__ import annotations

import base64
import binascii
import json
from pathlib import Path
from typing import Any

from services.common.files import write_atomic
from services.common.images import PNG_SIGNATURE
from services.common.schemas import ImagePayload


def write_json(path: Path, data: Any, indent: int = 2) -> None:
    """``data`` as JSON at ``path`` (its directory made if missing), atomically: a temporary
    file, then ``os.replace``."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(path), (json.dumps(data, indent=indent) + "\n").encode())


def png_bytes(payload: ImagePayload) -> bytes:
    """The PNG bytes of a payload, as they came (no re-encode)."""
    try:
        data = base64.b64decode(payload.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"image payload is not valid base64: {exc}") from exc
    if not data.startswith(PNG_SIGNATURE):
        raise ValueError(f"image payload is not a PNG (format {payload.format!r}, first bytes {data[:8]!r})")
    return data
