"""The one settings pattern: a typed pydantic-settings object per service, read from
the environment (``REFLECTVLM_<SERVICE>_<FIELD>``), with :func:`load_settings`
turning bad values into a :class:`SettingsError` that names the variable.

Every field's environment variable is listed in docs/configuration.md, which
``scripts/configuration_doc.py`` generates from these classes; a test checks it is current.
"""

from __future__ import annotations

import os
from typing import Any, Literal, TypeVar

import pydantic_settings
from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from .schemas import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE

LogLevel = Literal["critical", "error", "warning", "info", "debug"]


class SettingsError(ValueError):
    """A setting that came with a value that does not fit; says which variable,
    the value that came, and what was expected."""


class ServiceSettings(BaseSettings):
    """What every HTTP service has. Subclasses set ``env_prefix`` and a ``port`` default."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_", extra="ignore", case_sensitive=False)

    host: str = Field("127.0.0.1", description="address to bind (loopback unless told otherwise)")
    port: int = Field(ge=0, le=65535, description="TCP port to listen on")
    log_level: LogLevel = Field("info", description="critical, error, warning, info or debug")
    workers: int = Field(1, ge=1, le=256, description="uvicorn worker processes")
    max_body_bytes: int = Field(
        32 * 1024 * 1024, ge=1024, description="largest request body accepted (bytes); larger is a 413"
    )
    auth_token: SecretStr | None = Field(
        None,
        description="when set, every route except /healthz, /readyz and /metrics needs 'Authorization: Bearer <token>'",
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_log_level(cls, value: Any) -> Any:
        return value.strip().lower() if isinstance(value, str) else value

    @field_validator("auth_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value


class SimWorkerSettings(ServiceSettings):
    """Settings of the sim_worker service (``REFLECTVLM_SIM_*``)."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_SIM_", extra="ignore", case_sensitive=False)

    port: int = Field(8001, ge=0, le=65535, description="TCP port to listen on")
    model_cache_size: int = Field(
        16, ge=1,
        description="compiled MuJoCo scenes kept in memory (LRU, keyed by task; each with its renderer is ~90 MB)"
    )
    default_image_size: int = Field(
        224,
        ge=MIN_IMAGE_SIDE,
        le=MAX_IMAGE_SIDE,
        description="side of rendered images when a request gives no image_size",
    )
    max_image_size: int = Field(
        1024, ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE, description="largest image side a request may ask for"
    )
    state_key: SecretStr | None = Field(
        None, description="sign state tokens with this key (HMAC-SHA256) and refuse unsigned or edited ones; "
        "give every replica of a fleet the same key (unset: tokens are not signed)"
    )

    @field_validator("state_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    def state_key_bytes(self) -> bytes | None:
        return self.state_key.get_secret_value().encode() if self.state_key else None

    @model_validator(mode="after")
    def _default_fits(self) -> SimWorkerSettings:
        if self.default_image_size > self.max_image_size:
            raise ValueError(
                f"default_image_size ({self.default_image_size}) must be <= max_image_size ({self.max_image_size})"
            )
        return self


S = TypeVar("S", bound=BaseSettings)


def env_prefix(cls: type[BaseSettings]) -> str:
    return str(cls.model_config.get("env_prefix", ""))


def env_var(cls: type[BaseSettings], field: str) -> str:
    """The environment variable that sets ``field`` of ``cls``."""
    return f"{env_prefix(cls)}{field}".upper()


def env_vars(cls: type[BaseSettings]) -> dict[str, str]:
    """``{ENV_VAR: description}`` for every field of ``cls``."""
    return {env_var(cls, name): (info.description or "") for name, info in cls.model_fields.items()}


def _brief(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _expected(msg: str) -> str:
    """Pydantic's "Input should be X" as "X" (for "got ..., expected X")."""
    prefix = "Input should be "
    if msg.startswith(prefix):
        rest = msg[len(prefix) :]
        return "a value " + rest if rest.startswith(("greater", "less")) else rest
    return msg[:1].lower() + msg[1:]


def load_settings(cls: type[S], **overrides: Any) -> S:
    """Build ``cls`` from the environment, with ``overrides`` (e.g. CLI flags) on top.

    Raises :class:`SettingsError` naming each bad variable, the value that came and
    what was expected.
    """
    try:
        return cls(**overrides)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = err.get("loc") or ()
            msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
            if not loc:
                problems.append(msg)
                continue
            field = str(loc[0])
            var = env_var(cls, field)
            if field in overrides:
                source = f"{field} (argument; env {var})"
                got = overrides[field]
            elif var in {k.upper() for k in os.environ}:
                source = var
                got = next(v for k, v in os.environ.items() if k.upper() == var)
            else:
                source = var
                got = err.get("input")
            if err.get("type") == "missing":
                problems.append(f"{source}: not set, a value is required")
            else:
                problems.append(f"{source}: got {_brief(got)}, expected {_expected(msg)}")
        raise SettingsError(f"invalid {cls.__name__}: " + "; ".join(problems)) from exc
    except pydantic_settings.SettingsError as exc:
        raise SettingsError(f"invalid {cls.__name__}: {exc}") from exc


__all__ = [
    "LogLevel",
    "ServiceSettings",
    "SettingsError",
    "SimWorkerSettings",
    "env_prefix",
    "env_var",
    "env_vars",
    "load_settings",
]


from pathlib import Path  # noqa: E402
from typing import Annotated  # noqa: E402

from pydantic_settings import NoDecode  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]  # the parent of the ``services`` package
DEFAULT_RELOAD_ROOTS = ("models", "runs")  # the shipped checkpoints, and what DAgger and training write


def _path_list(value: Any) -> Any:
    """A list of paths from the environment: a JSON list, or comma-separated."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            import json

            try:
                return json.loads(text)
            except ValueError as exc:
                raise ValueError(f"not a JSON list of paths ({exc}); or give them comma-separated") from exc
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


class ModelServerSettings(BaseSettings):
    """What both model servers (vlm_server, dynamics_server) have besides the common
    fields of :class:`ServiceSettings`: the checkpoint served at start (each server
    gives its own default) and who may swap it with ``POST /admin/reload``, from where.
    A mixin, listed before ``ServiceSettings`` (``class X(ModelServerSettings,
    ServiceSettings)``), so the service classes stay the direct subclasses of
    ``ServiceSettings`` and the common fields come first."""

    checkpoint: str

    reload_roots: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: list(DEFAULT_RELOAD_ROOTS),
        description="directories POST /admin/reload may load checkpoints from (comma-separated or a JSON list; "
        "relative: to the repo root); a relative checkpoint resolves under them, first match wins; a path "
        "outside them (through a symlink or `..` too) is a 403; empty: no reloads",
    )
    allow_unauthenticated_reload: bool = Field(
        False,
        description="allow POST /admin/reload when no auth_token is set (else it is a 403 until a token is set); "
        "with a token set, the token's holders may always reload",
    )

    @field_validator("reload_roots", mode="before")
    @classmethod
    def _split_roots(cls, value: Any) -> Any:
        return _path_list(value)

    @field_validator("reload_roots")
    @classmethod
    def _check_roots(cls, value: list[str]) -> list[str]:
        for root in value:
            if not root.strip() or "\x00" in root:
                raise ValueError(f"every reload root must be a directory path, got {root!r}")
        return [root.strip() for root in value]

    def checkpoint_path(self, checkpoint: str | None = None) -> Path:
        """``checkpoint`` (default: this setting) as a path; relative resolves against the repo root."""
        path = Path(checkpoint if checkpoint is not None else self.checkpoint).expanduser()
        return path if path.is_absolute() else REPO_ROOT / path

    def reload_root_paths(self) -> list[Path]:
        """The reload roots as absolute paths (relative ones under the repo root), not yet resolved."""
        return [path if (path := Path(root)).is_absolute() else REPO_ROOT / path for root in self.reload_roots]


class VLMServerSettings(ModelServerSettings, ServiceSettings):
    """Settings of the vlm_server service (``REFLECTVLM_VLM_*``)."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_VLM_", extra="ignore", case_sensitive=False)

    port: int = Field(8002, ge=0, le=65535, description="TCP port to listen on")
    checkpoint: str = Field(
        "models/vlm-default",
        min_length=1,
        description="the checkpoint to serve: a local save_pretrained directory (relative paths: to the repo root)",
    )
    max_batch_size: int = Field(16, ge=1, le=1024, description="score requests run together in one forward pass")
    max_wait_ms: float = Field(
        0.0, ge=0, le=10_000,
        description="how long the first request of a batch waits for others (milliseconds); 0 = greedy: a batch "
        "starts at once with what is queued, and requests arriving meanwhile form the next one",
    )
    max_queue: int = Field(
        256, ge=1,
        description="requests waiting at most (propose, reflect and chat completions share the queue); more are "
        "answered 503 + Retry-After",
    )
    torch_threads: int = Field(2, ge=1, le=256, description="torch intra-op threads for the model")
    image_max_side: int = Field(
        1024, ge=MIN_IMAGE_SIDE, le=4096, description="largest width or height of an image a request may send"
    )
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="where the model runs: cpu, cuda or auto")
    dtype: Literal["float32", "float16", "bfloat16"] = Field(
        "float32", description="weights and activations (float16 or bfloat16 halve a real LLaVA-1.5's memory on a GPU)"
    )
    max_prompt_chars: int = Field(
        8192, ge=16, le=1_000_000,
        description="longest prompt /v1/chat/completions takes: characters of the user messages' text (images "
        "not counted); longer is a 413",
    )


__all__ += ["DEFAULT_RELOAD_ROOTS", "REPO_ROOT", "ModelServerSettings", "VLMServerSettings"]





class DynamicsServerSettings(ModelServerSettings, ServiceSettings):
    """Settings of the dynamics_server service (``REFLECTVLM_DYN_*``)."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_DYN_", extra="ignore", case_sensitive=False)

    port: int = Field(8003, ge=0, le=65535, description="TCP port to listen on")
    checkpoint: str = Field(
        "models/dynamics-default",
        min_length=1,
        description="the dynamics model to serve: a local diffusers InstructPix2Pix directory (relative paths: to "
        "the repo root)",
    )
    max_batch_size: int = Field(8, ge=1, le=256, description="imagined images sampled together in one pipeline call")
    max_wait_ms: float = Field(
        0.0, ge=0, le=10_000,
        description="how long the first image of a batch waits for others (milliseconds); 0 = greedy",
    )
    max_queue: int = Field(64, ge=1, description="imagine steps waiting at most; more are answered 503 + Retry-After")
    torch_threads: int = Field(2, ge=1, le=256, description="torch intra-op threads for the model")
    image_max_side: int = Field(
        1024, ge=MIN_IMAGE_SIDE, le=4096, description="largest side of the (square) image a request may send"
    )
    max_actions: int = Field(10, ge=1, le=50, description="most actions one request may chain")
    max_inference_steps: int = Field(100, ge=1, le=1000, description="most denoising steps a request may ask for")
    default_inference_steps: int | None = Field(
        None, ge=1, le=1000, description="denoising steps when a request gives none (unset: the checkpoint's own)"
    )
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="where the model runs: cpu, cuda or auto")

    @field_validator("default_inference_steps", mode="before")
    @classmethod
    def _empty_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @model_validator(mode="after")
    def _default_fits(self) -> DynamicsServerSettings:
        if self.default_inference_steps is not None and self.default_inference_steps > self.max_inference_steps:
            raise ValueError(f"default_inference_steps ({self.default_inference_steps}) must be <= "
                             f"max_inference_steps ({self.max_inference_steps})")
        return self


__all__ += ["DynamicsServerSettings"]
