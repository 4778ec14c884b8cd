"""The orchestrator's settings (``REFLECTVLM_ORCH_*``), its DAgger queue's and workers'
(``REFLECTVLM_WORKER_*``) and the zero-shot planner's (``REFLECTVLM_ZERO_SHOT_*``), in the
one settings pattern of :mod:`services.common.settings` (``load_settings``, ``env_var``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from services.common.settings import REPO_ROOT, LogLevel, ServiceSettings, env_var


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


def _redis_url(value: str) -> str:
    if not value.startswith(("redis://", "rediss://", "unix://")):
        raise ValueError(f"a redis://host:port/db URL, got {value!r}")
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
    max_evaluation_episodes: int = Field(
        5000, ge=1, description="episodes one POST /v1/evaluations may ask for at most (tasks x seeds x modes, "
        "after its limit); a larger request is a 422 before any task is built"
    )
    record_ttl_s: int = Field(
        7 * 24 * 3600, ge=1, description="how long episode and evaluation records stay in Redis (seconds)"
    )
    frame_ttl_s: int = Field(24 * 3600, ge=1, description="how long an episode's frames stay in Redis (seconds)")
    replica_lease_s: float = Field(
        30.0, ge=1, le=3600,
        description="lease of a live replica in Redis, renewed every third of it; running records of a replica "
        "whose lease expired (killed, lost) are marked interrupted by any live replica (seconds)",
    )
    final_write_retry_s: float = Field(
        30.0, ge=0, le=600,
        description="how long the final state of an episode or evaluation is retried while Redis is unavailable, "
        "then again on every heartbeat (seconds)",
    )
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
        return _redis_url(value)

    def runs_path(self) -> Path:
        path = Path(self.runs_dir).expanduser()
        return path if path.is_absolute() else REPO_ROOT / path

    def zero_shot_base_url(self) -> str:
        return self.zero_shot_url or f"{self.vlm_url}/v1"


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
        return _redis_url(value)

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


# How the zero-shot planner constrains the answer (vLLM's field names; "none": free text)
ChoiceField = Literal["none", "guided_choice", "structured_outputs"]


class ZeroShotSettings(BaseSettings):
    """The zero-shot VLM endpoint (``REFLECTVLM_ZERO_SHOT_*``)."""

    model_config = SettingsConfigDict(env_prefix="REFLECTVLM_ZERO_SHOT_", extra="ignore", case_sensitive=False)

    base_url: str = Field(
        "http://127.0.0.1:8002/v1", min_length=1,
        description="base URL of an OpenAI-compatible API (POST {base_url}/chat/completions)",
    )
    model: str = Field("reflectvlm", min_length=1, description="the model name sent with each request")
    api_key: SecretStr | None = Field(None, description="sent as 'Authorization: Bearer <key>' when set")
    timeout_s: float = Field(120.0, gt=0, le=3600, description="seconds one request may take")
    image_side: int = Field(336, ge=16, le=4096, description="goal and current images are resized to this square")
    max_tokens: int = Field(16, ge=1, le=32768, description="new tokens at most in the answer")
    temperature: float = Field(0.0, ge=0, le=2, description="sampling temperature (the paper: 0)")
    retries: int = Field(4, ge=0, le=20, description="retries after a connection error, 429 or 503")
    backoff_s: float = Field(0.5, ge=0, le=60, description="first retry delay in seconds (doubles each retry)")
    choice_field: ChoiceField = Field(
        "none",
        description="send the board's legal actions as a constrained choice list, so the endpoint answers one: "
        "guided_choice (vLLM before 0.12, our vlm_server), structured_outputs ({\"choice\": [...]}, vLLM 0.12 "
        "and later, our vlm_server); none: free text, read leniently (the paper's baseline; OpenAI's API)",
    )

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, value: str) -> str:
        value = value.strip().rstrip("/")
        if not value.startswith(("http://", "https://")):
            raise ValueError(f"expected an http:// or https:// URL, got {value!r}")
        return value

    @property
    def chat_url(self) -> str:
        return f"{self.base_url}/chat/completions"
