"""Episode and evaluation records in Redis, so the orchestrator keeps no state in
process and any replica can answer for any episode (DESIGN.md 2, 3.4, 9).

Keys (``prefix`` defaults to ``reflectvlm``):

* ``{prefix}:episode:{id}``: the episode record as JSON (status, steps, success,
  model versions), rewritten after every step;
* ``{prefix}:episode:{id}:frames``: a hash ``frame name -> PNG bytes`` (``goal``,
  ``obs_000``, ``future_000`` ...), read back for filmstrips;
* ``{prefix}:evaluation:{id}``: an evaluation's status and summary as JSON.

Every key expires (``record_ttl_s``, ``frame_ttl_s``). Calls carry socket timeouts:
a Redis that is down or does not answer raises :class:`StoreUnavailable` with the
address and the cause, never a hang.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import redis
from redis.backoff import ExponentialBackoff
from redis.exceptions import RedisError
from redis.retry import Retry

from services.common.images import payload_to_png_bytes, png_bytes_to_payload
from services.common.schemas import ImagePayload

from .settings import OrchestratorSettings

DEFAULT_PREFIX = "reflectvlm"


class StoreUnavailable(RuntimeError):
    """Redis could not be reached or did not answer in time (the API answers 503)."""


def redacted_url(url: str) -> str:
    """``url`` without its password, for messages and logs."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.hostname or ""
    if parts.username:
        netloc = f"{parts.username}:***@{netloc}"
    else:
        netloc = f":***@{netloc}"
    if parts.port:
        netloc += f":{parts.port}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def new_id() -> str:
    return uuid.uuid4().hex


def now() -> float:
    return round(time.time(), 3)


class EpisodeStore:
    """Records over one Redis (redis-py, thread-safe connection pool)."""

    def __init__(
        self,
        redis_url: str = "redis://127.0.0.1:6379/0",
        prefix: str = DEFAULT_PREFIX,
        record_ttl_s: int = 7 * 24 * 3600,
        frame_ttl_s: int = 24 * 3600,
        timeout_s: float = 2.0,
    ) -> None:
        self.url = redis_url
        self.prefix = prefix
        self.record_ttl_s = record_ttl_s
        self.frame_ttl_s = frame_ttl_s
        self.redis = redis.Redis.from_url(
            redis_url,
            socket_timeout=timeout_s,
            socket_connect_timeout=timeout_s,
            # one quick retry (a pooled connection gone stale after a Redis restart), not
            # redis-py's default of several with seconds of backoff: a dead Redis is a fast 503
            retry=Retry(ExponentialBackoff(cap=0.2, base=0.05), 1),
            health_check_interval=30,
        )

    @classmethod
    def from_settings(cls, settings: OrchestratorSettings) -> EpisodeStore:
        return cls(settings.redis_url, settings.redis_prefix, settings.record_ttl_s, settings.frame_ttl_s,
                   settings.redis_timeout_s)

    # --- keys ---------------------------------------------------------------

    def episode_key(self, episode_id: str) -> str:
        return f"{self.prefix}:episode:{episode_id}"

    def frames_key(self, episode_id: str) -> str:
        return f"{self.prefix}:episode:{episode_id}:frames"

    def evaluation_key(self, evaluation_id: str) -> str:
        return f"{self.prefix}:evaluation:{evaluation_id}"

    # --- plumbing -----------------------------------------------------------

    def _call(self, what: str, fn, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RedisError as exc:
            raise StoreUnavailable(
                f"Redis at {redacted_url(self.url)} is unavailable ({what}): {type(exc).__name__}: {exc}"
            ) from exc

    def ping(self) -> None:
        """Raises :class:`StoreUnavailable` unless Redis answers."""
        self._call("ping", self.redis.ping)

    def _put_json(self, key: str, doc: dict, what: str) -> None:
        self._call(what, self.redis.set, key, json.dumps(doc), ex=self.record_ttl_s)

    def _get_json(self, key: str, what: str) -> dict | None:
        raw = self._call(what, self.redis.get, key)
        return None if raw is None else json.loads(raw)

    # --- episodes -----------------------------------------------------------

    def save_episode(self, episode_id: str, doc: dict) -> None:
        """Write the whole record (and refresh the TTL of its frames)."""
        def write() -> None:
            pipe = self.redis.pipeline(transaction=False)
            pipe.set(self.episode_key(episode_id), json.dumps(doc), ex=self.record_ttl_s)
            pipe.expire(self.frames_key(episode_id), self.frame_ttl_s)
            pipe.execute()

        self._call("saving an episode", write)

    def get_episode(self, episode_id: str) -> dict | None:
        return self._get_json(self.episode_key(episode_id), "reading an episode")

    def frames(self, episode_id: str) -> RedisFrames:
        return RedisFrames(self, episode_id)

    # --- evaluations --------------------------------------------------------

    def save_evaluation(self, evaluation_id: str, doc: dict) -> None:
        self._put_json(self.evaluation_key(evaluation_id), doc, "saving an evaluation")

    def get_evaluation(self, evaluation_id: str) -> dict | None:
        return self._get_json(self.evaluation_key(evaluation_id), "reading an evaluation")

    # --- housekeeping -------------------------------------------------------

    def keys(self) -> list[str]:
        """Every key under this store's prefix."""
        found = self._call("listing keys", lambda: list(self.redis.scan_iter(match=f"{self.prefix}:*", count=500)))
        return [key.decode() if isinstance(key, bytes) else key for key in found]

    def clear(self) -> int:
        """Delete every key under this store's prefix (tests); returns how many."""
        keys = list(self.keys())
        if keys:
            self._call("deleting keys", self.redis.delete, *keys)
        return len(keys)

    def close(self) -> None:
        self.redis.close()


class RedisFrames:
    """An episode's images in one Redis hash; meets ``FrameSink`` and ``FrameSource``
    of :mod:`orchestrator.episode`. Values are PNG bytes."""

    def __init__(self, store: EpisodeStore, episode_id: str) -> None:
        self.store = store
        self.key = store.frames_key(episode_id)

    def put(self, name: str, image: ImagePayload) -> None:
        png = payload_to_png_bytes(image)

        def write() -> None:
            pipe = self.store.redis.pipeline(transaction=False)
            pipe.hset(self.key, name, png)
            pipe.expire(self.key, self.store.frame_ttl_s)
            pipe.execute()

        self.store._call("saving a frame", write)

    def get(self, name: str) -> ImagePayload | None:
        png = self.store._call("reading a frame", self.store.redis.hget, self.key, name)
        return None if png is None else png_bytes_to_payload(png)

    def names(self) -> list[str]:
        return sorted(n.decode() for n in self.store._call("listing frames", self.store.redis.hkeys, self.key))


__all__ = ["DEFAULT_PREFIX", "EpisodeStore", "RedisFrames", "StoreUnavailable", "new_id", "now", "redacted_url"]
