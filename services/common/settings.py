"""The one settings pattern: a typed pydantic-settings object per service, read from
the environment (``REFLECTVLM_<SERVICE>_<FIELD>``), with :func:`load_settings`
turning bad values into a :class:`SettingsError` that names the variable.

Every field's environment variable is listed in README.md ("Configuration"); a test
checks the table stays complete.
"""

from __future__ import annotations

import json
import os
from typing import Annotated, Any, Literal, TypeVar

import pydantic_settings
from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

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

REPO_ROOT = Path(__file__).resolve().parents[2]  # the parent of the ``services`` package


class VLMServerSettings(ServiceSettings):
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
    max_queue: int = Field(256, ge=1, description="score requests waiting at most; more are answered 503 + Retry-After")
    torch_threads: int = Field(2, ge=1, le=256, description="torch intra-op threads for the model")
    image_max_side: int = Field(
        1024, ge=MIN_IMAGE_SIDE, le=4096, description="largest width or height of an image a request may send"
    )
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="where the model runs: cpu, cuda or auto")
    dtype: Literal["float32", "float16", "bfloat16"] = Field(
        "float32", description="weights and activations (float16 or bfloat16 halve a real LLaVA-1.5's memory on a GPU)"
    )

    def checkpoint_path(self, checkpoint: str | None = None) -> Path:
        """``checkpoint`` (default: this setting) as a path; relative resolves against the repo root."""
        path = Path(checkpoint if checkpoint is not None else self.checkpoint).expanduser()
        return path if path.is_absolute() else REPO_ROOT / path


__all__ += ["REPO_ROOT", "VLMServerSettings"]



def _url_list(value: Any) -> Any:
    """A list of URLs from the environment: JSON (``["http://a", "http://b"]``) or comma-separated."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            try:
                return json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"a JSON list of URLs or comma-separated URLs ({exc})") from exc
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


def _http_url(value: str, what: str) -> str:
    value = value.strip().rstrip("/")
    if not value.startswith(("http://", "https://")):
        raise ValueError(f"{what} must start with http:// or https://, got {value!r}")
    return value


class ServiceCallSettings(BaseSettings):
    """How a process calls the services (the orchestrator, DAgger workers): the
    sim worker replicas it steps on, timeouts, retries and the bearer token."""

    sim_urls: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="sim_worker replicas (comma-separated or a JSON list), used round robin"
    )
    service_timeout_s: float = Field(60.0, gt=0, le=3600, description="timeout of one call to a service (seconds)")
    service_retries: int = Field(4, ge=0, le=20, description="retries of a service call on a connection error or 503")
    service_auth_token: SecretStr | None = Field(
        None, description="bearer token sent to the services this process calls (when they require one)"
    )

    @field_validator("sim_urls", mode="before")
    @classmethod
    def _split_urls(cls, value: Any) -> Any:
        return _url_list(value)

    @field_validator("sim_urls")
    @classmethod
    def _check_sim_urls(cls, value: list[str]) -> list[str]:
        return [_http_url(v, "every sim URL") for v in value]

    @field_validator("service_auth_token", mode="before")
    @classmethod
    def _empty_service_token_is_none(cls, value: Any) -> Any:  # a name of its own: ServiceSettings has the other
        return None if isinstance(value, str) and not value.strip() else value

    def service_token(self) -> str | None:
        return self.service_auth_token.get_secret_value() if self.service_auth_token else None

    def client_options(self) -> dict[str, Any]:
        """Keyword arguments of the HTTP role clients (``orchestrator.clients``)."""
        return {"timeout": self.service_timeout_s, "retries": self.service_retries, "token": self.service_token()}


class OrchestratorSettings(ServiceCallSettings, ServiceSettings):
    """Settings of the orchestrator API (``REFLECTVLM_ORCH_*``): where Redis and the
    other services are, how many episodes run at once, how long records live."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_ORCH_", extra="ignore", case_sensitive=False)

    port: int = Field(8000, ge=0, le=65535, description="TCP port to listen on")
    redis_url: str = Field(
        "redis://127.0.0.1:6379/0", min_length=1, description="Redis holding episode and evaluation records"
    )
    redis_prefix: str = Field(
        "reflectvlm", min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$",
        description="first part of every Redis key (reflectvlm:episode:<id>); give tests their own",
    )
    redis_timeout_s: float = Field(
        2.0, gt=0, le=60, description="socket timeout of Redis calls (seconds); a Redis that does not answer is a 503"
    )
    sim_urls: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["http://127.0.0.1:8001"],
        min_length=1,
        description="sim_worker replicas (comma-separated or a JSON list), used round robin with retries",
    )
    vlm_url: str = Field("http://127.0.0.1:8002", description="the vlm_server (propose, reflect, mcts modes)")
    dynamics_url: str | None = Field(
        None, description="the dynamics_server (reflect-diffusion mode); unset: that mode is unavailable"
    )
    zero_shot_url: str | None = Field(
        None,
        description="OpenAI-compatible base URL for the zero-shot mode (unset: REFLECTVLM_ZERO_SHOT_BASE_URL "
        "when that is set, else the vlm_server's <vlm_url>/v1)",
    )
    zero_shot_model: str | None = Field(
        None, description="model name sent to the zero-shot endpoint (unset: REFLECTVLM_ZERO_SHOT_MODEL or its default)"
    )
    episode_workers: int = Field(2, ge=1, le=256, description="episodes this replica runs at once")
    max_pending_episodes: int = Field(
        256, ge=1, description="episodes waiting for a worker at most; more are answered 503 + Retry-After"
    )
    evaluation_workers: int = Field(1, ge=1, le=64, description="evaluations this replica runs at once")
    max_steps_limit: int = Field(500, ge=1, description="largest max_steps a request may ask for")
    record_ttl_s: int = Field(
        7 * 24 * 3600, ge=1, description="how long episode and evaluation records stay in Redis (seconds)"
    )
    frame_ttl_s: int = Field(24 * 3600, ge=1, description="how long an episode's frames stay in Redis (seconds)")
    runs_dir: str = Field(
        "runs/api",
        min_length=1,
        description="where evaluations write their run directories (relative: to the repo root)",
    )

    @field_validator("vlm_url")
    @classmethod
    def _check_vlm_url(cls, value: str) -> str:
        return _http_url(value, "the vlm_server URL")

    @field_validator("dynamics_url", "zero_shot_url", "zero_shot_model", mode="before")
    @classmethod
    def _empty_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("dynamics_url", "zero_shot_url")
    @classmethod
    def _check_optional_url(cls, value: str | None) -> str | None:
        return None if value is None else _http_url(value, "a service URL")

    @field_validator("redis_url")
    @classmethod
    def _check_redis_url(cls, value: str) -> str:
        if not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"a redis://host:port/db URL, got {value!r}")
        return value

    def runs_path(self) -> Path:
        path = Path(self.runs_dir).expanduser()
        return path if path.is_absolute() else REPO_ROOT / path

    def zero_shot_base_url(self) -> str:
        return self.zero_shot_url or f"{self.vlm_url}/v1"


__all__ += ["OrchestratorSettings"]


class DynamicsServerSettings(ServiceSettings):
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

    def checkpoint_path(self, checkpoint: str | None = None) -> Path:
        """``checkpoint`` (default: this setting) as a path; relative resolves against the repo root."""
        path = Path(checkpoint if checkpoint is not None else self.checkpoint).expanduser()
        return path if path.is_absolute() else REPO_ROOT / path


__all__ += ["DynamicsServerSettings"]


class WorkerSettings(ServiceCallSettings):
    """Settings of the DAgger job queue and its workers (``REFLECTVLM_WORKER_*``): read
    by ``reflectvlm worker`` (what it pulls and how it runs an episode) and by whoever
    enqueues (``reflectvlm dagger``, the orchestrator API: retries, time limit, TTLs)."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_WORKER_", extra="ignore", case_sensitive=False)

    redis_url: str = Field("redis://127.0.0.1:6379/0", min_length=1, description="Redis holding the job queue")
    queue: str = Field(
        "reflectvlm-dagger", min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\-]+$",
        description="name of the RQ queue rollout jobs go through",
    )
    redis_timeout_s: float = Field(
        5.0, gt=0, le=300, description="connect and socket timeout of Redis calls made to enqueue and query (seconds)"
    )
    job_timeout_s: int = Field(1800, ge=1, description="time limit of one rollout job (seconds); past it the job fails")
    job_retries: int = Field(
        3, ge=1, le=100, description="times a failed or abandoned job is delivered again before it is kept as failed"
    )
    retry_backoff_s: int = Field(
        5, ge=0, le=3600, description="delay before the first retry (seconds); doubles with each further retry"
    )
    result_ttl_s: int = Field(
        7 * 24 * 3600, ge=1, description="how long a finished job's status and result stay queryable"
    )
    failure_ttl_s: int = Field(30 * 24 * 3600, ge=1, description="how long a failed job stays, with its error")
    heartbeat_ttl_s: int = Field(
        30, ge=1, le=3600,
        description="a running job whose worker has not sent a heartbeat for this long is abandoned and redelivered",
    )
    maintenance_interval_s: float = Field(
        5.0, gt=0, le=600, description="how often a worker looks for abandoned jobs and retries that are due (seconds)"
    )
    reconnect_max_s: float = Field(
        30.0, gt=0, le=3600, description="longest wait between attempts to reach Redis (the wait doubles up to it)"
    )
    redis_give_up_s: float = Field(
        0.0, ge=0, description="a worker that cannot reach Redis for this long exits with status 3 (0: never)"
    )
    worker_ttl_s: int = Field(
        60, ge=20, le=3600, description="an idle worker's registration expires after this long without a heartbeat"
    )
    sim_urls: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="sim_worker replicas a worker steps episodes on (comma-separated or a JSON list); "
        "empty: a simulator in the worker process",
    )
    vlm_url: str | None = Field(
        None, description="the vlm_server a worker asks for learner actions; unset: the job's checkpoint in process"
    )
    torch_threads: int = Field(1, ge=1, le=256, description="torch threads of the in-process VLM")
    sim_cache_size: int = Field(4, ge=1, description="compiled scenes the in-process simulator keeps")
    log_level: LogLevel = Field("info", description="critical, error, warning, info or debug")
    step_delay_s: float = Field(
        0.0, ge=0, le=60, description="sleep after every episode step (seconds; for tests that need a slow job)"
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_log_level(cls, value: Any) -> Any:
        return value.strip().lower() if isinstance(value, str) else value

    @field_validator("vlm_url", mode="before")
    @classmethod
    def _empty_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("vlm_url")
    @classmethod
    def _check_vlm_url(cls, value: str | None) -> str | None:
        return None if value is None else _http_url(value, "the vlm_server URL")

    @field_validator("redis_url")
    @classmethod
    def _check_redis_url(cls, value: str) -> str:
        if not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"a redis://host:port/db URL, got {value!r}")
        return value

    def retry_intervals(self) -> list[int]:
        """Seconds before each retry: the backoff, doubled each time."""
        return [self.retry_backoff_s * 2**i for i in range(self.job_retries)]

    def to_env(self) -> dict[str, str]:
        """These settings as ``REFLECTVLM_WORKER_*`` variables (for child worker processes)."""
        env = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if value is None:
                env[env_var(type(self), name)] = ""
            elif isinstance(value, list):
                env[env_var(type(self), name)] = json.dumps(value)
            elif isinstance(value, SecretStr):
                env[env_var(type(self), name)] = value.get_secret_value()
            else:
                env[env_var(type(self), name)] = str(value)
        return env


__all__ += ["WorkerSettings"]
