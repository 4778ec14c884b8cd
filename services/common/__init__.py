"""Shared by every service: wire schemas, action grammar, image codec, settings, the
version and HTTP helpers.

The pure parts are re-exported here. The HTTP helpers (``services.common.http``)
pull in FastAPI and Prometheus, so they load only when first used.
"""

from __future__ import annotations

from typing import Any

from .actions import (
    ACTION_FORMS,
    COLORS,
    DONE,
    VERBS,
    Action,
    ActionError,
    format_action,
    legal_actions,
    normalize_action,
    parse_action,
    sort_colors,
)
from .images import ImageError, decode_image, encode_image, image_to_png_bytes, png_bytes_to_image
from .schemas import (
    DescribeRequest,
    DescribeResponse,
    ErrorResponse,
    ExpertRequest,
    ExpertResponse,
    ImagePayload,
    ImageSize,
    PieceInfo,
    ResetRequest,
    ResetResponse,
    RolloutRequest,
    RolloutResponse,
    StepRequest,
    StepResponse,
    TaskSpec,
    image_size_wh,
)
from .settings import ServiceSettings, SettingsError, SimWorkerSettings, load_settings
from .version import VERSION

_HTTP_NAMES = frozenset({"ClientError", "NotReady", "configure_logging", "create_app", "get_request_id", "run_server"})


def __getattr__(name: str) -> Any:
    if name in _HTTP_NAMES:
        from . import http

        return getattr(http, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ACTION_FORMS",
    "COLORS",
    "DONE",
    "VERBS",
    "VERSION",
    "Action",
    "ActionError",
    "ClientError",
    "DescribeRequest",
    "DescribeResponse",
    "ErrorResponse",
    "ExpertRequest",
    "ExpertResponse",
    "ImageError",
    "ImagePayload",
    "ImageSize",
    "NotReady",
    "PieceInfo",
    "ResetRequest",
    "ResetResponse",
    "RolloutRequest",
    "RolloutResponse",
    "ServiceSettings",
    "SettingsError",
    "SimWorkerSettings",
    "StepRequest",
    "StepResponse",
    "TaskSpec",
    "configure_logging",
    "create_app",
    "decode_image",
    "encode_image",
    "format_action",
    "get_request_id",
    "image_size_wh",
    "image_to_png_bytes",
    "legal_actions",
    "load_settings",
    "normalize_action",
    "parse_action",
    "png_bytes_to_image",
    "run_server",
    "sort_colors",
]
