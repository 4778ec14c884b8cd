"""Episode and evaluation records in Redis, so the orchestrator keeps no state in
process and any replica can answer for any episode (DESIGN.md 2, 3.4, 9).

Keys (``prefix`` defaults to ``reflectvlm``):

* ``{prefix}:episode:{id}``: the episode record as JSON (status, steps, success,
  model versions), rewritten after every step;
* ``{prefix}:episode:{id}:frames``: a hash ``frame name -> PNG bytes`` (``goal``,
  ``obs_000``, ``future_000`` ...), read back for filmstrips;
* ``{prefix}:evaluation:{id}``: an evaluation's status and summary as JSON;
* ``{prefix}:running``: a hash ``episode:<id>`` / ``evaluation:<id>`` -> the replica
  running it, for every record whose status is ``running`` (written with the record);
* ``{prefix}:replica:{replica}``: the lease of a live orchestrator replica, a key with
  a short TTL its heartbeat renews. A running record whose replica has no lease was
  left by a replica that died (``kill -9``, a lost node): :meth:`EpisodeStore.orphans`
  finds those and :meth:`EpisodeStore.mark_interrupted` ends them.

Every record key expires (``record_ttl_s``, ``frame_ttl_s``). Calls carry socket
timeouts: a Redis that is down or does not answer raises :class:`StoreUnavailable`
with the address and the cause, never a hang; :meth:`EpisodeStore.save` can retry
with a bounded backoff (the final state of a record must not be lost to a blip).
"""

from __future__ import annotations

import json
import logging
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
KINDS = ("episode", "evaluation")
logger = logging.getLogger("reflectvlm.orchestrator")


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

    def record_key(self, kind: str, ident: str) -> str:
        if kind not in KINDS:
            raise ValueError(f"a record kind is one of {', '.join(KINDS)}, got {kind!r}")
        return f"{self.prefix}:{kind}:{ident}"

    @property
    def running_key(self) -> str:
        return f"{self.prefix}:running"

    def lease_key(self, replica: str) -> str:
        return f"{self.prefix}:replica:{replica}"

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

    def _get_json(self, key: str, what: str) -> dict | None:
        raw = self._call(what, self.redis.get, key)
        return None if raw is None else json.loads(raw)

    # --- episodes -----------------------------------------------------------

    def _queue_write(self, pipe, kind: str, ident: str, doc: dict) -> None:
        """Queue on ``pipe`` what storing a record is: the record with its TTL (an
        episode's frames get theirs refreshed), and its entry in the index of running
        records (listed while ``running``, dropped otherwise)."""
        pipe.set(self.record_key(kind, ident), json.dumps(doc), ex=self.record_ttl_s)
        if kind == "episode":
            pipe.expire(self.frames_key(ident), self.frame_ttl_s)
        if doc.get("status") == "running":
            pipe.hset(self.running_key, f"{kind}:{ident}", doc.get("replica") or "")
        else:
            pipe.hdel(self.running_key, f"{kind}:{ident}")

    def save(self, kind: str, ident: str, doc: dict, retry_s: float = 0.0) -> None:
        """Write the whole record (episodes: and refresh the TTL of their frames), and
        list it in (status ``running``) or drop it from the index of running records.
        ``retry_s`` > 0: while Redis is unavailable, try again with a backoff (0.1 s
        doubling to 2 s) for up to that long before raising :class:`StoreUnavailable`."""
        def write() -> None:
            pipe = self.redis.pipeline(transaction=True)
            self._queue_write(pipe, kind, ident, doc)
            pipe.execute()

        deadline = time.monotonic() + retry_s
        delay = 0.1
        while True:
            try:
                self._call(f"saving an {kind}", write)
                return
            except StoreUnavailable as exc:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise
                logger.debug("%s %s not stored yet, retrying in %.1f s: %s", kind, ident, min(delay, left), exc)
                time.sleep(min(delay, left))
                delay = min(2 * delay, 2.0)

    def save_episode(self, episode_id: str, doc: dict) -> None:
        """Write the whole record (and refresh the TTL of its frames)."""
        self.save("episode", episode_id, doc)

    def get_episode(self, episode_id: str) -> dict | None:
        return self._get_json(self.episode_key(episode_id), "reading an episode")

    def frames(self, episode_id: str) -> RedisFrames:
        return RedisFrames(self, episode_id)

    # --- evaluations --------------------------------------------------------

    def save_evaluation(self, evaluation_id: str, doc: dict) -> None:
        self.save("evaluation", evaluation_id, doc)

    def get_evaluation(self, evaluation_id: str) -> dict | None:
        return self._get_json(self.evaluation_key(evaluation_id), "reading an evaluation")

    def get(self, kind: str, ident: str) -> dict | None:
        return self._get_json(self.record_key(kind, ident), f"reading an {kind}")

    def replace_if(self, kind: str, ident: str, expect: dict, doc: dict) -> bool:
        """Write ``doc`` over the record only if the stored one still has the values of
        ``expect`` (e.g. ``{"status": "running", "replica": r}``), atomically (WATCH);
        ``False``, and nothing written, when it does not (or is gone)."""
        key = self.record_key(kind, ident)

        def swap(pipe) -> bool:
            raw = pipe.get(key)
            current = None if raw is None else json.loads(raw)
            if current is None or any(current.get(k) != v for k, v in expect.items()):
                pipe.multi()  # an empty transaction: nothing to write
                return False
            pipe.multi()
            self._queue_write(pipe, kind, ident, doc)
            return True

        return bool(self._call(f"updating an {kind}", self.redis.transaction, swap, key, value_from_callable=True))

    # --- replicas: leases and the records a dead one left running -----------

    def renew_lease(self, replica: str, ttl_s: float) -> bool:
        """Hold (or renew) ``replica``'s lease for ``ttl_s``; ``True`` if it was held
        already, ``False`` if it is new or had lapsed (expired in a long outage)."""
        pipe = self.redis.pipeline(transaction=True)
        pipe.exists(self.lease_key(replica))
        pipe.set(self.lease_key(replica), str(now()), px=max(1, int(ttl_s * 1000)))
        held, _ = self._call("renewing a replica lease", pipe.execute)
        return bool(held)

    def release_lease(self, replica: str) -> None:
        self._call("releasing a replica lease", self.redis.delete, self.lease_key(replica))

    def lease_held(self, replica: str) -> bool:
        return bool(self._call("reading a replica lease", self.redis.exists, self.lease_key(replica)))

    def running_records(self) -> dict[tuple[str, str], str]:
        """``(kind, id) -> replica`` for every record the index lists as running."""
        raw = self._call("listing running records", self.redis.hgetall, self.running_key)
        out: dict[tuple[str, str], str] = {}
        for field, replica in raw.items():
            kind, _, ident = field.decode().partition(":")
            out[(kind, ident)] = replica.decode()
        return out

    def orphans(self, exclude: str | None = None) -> list[tuple[str, str, str]]:
        """``(kind, id, replica)`` of the running records whose replica holds no lease
        (it died, or stopped without storing their end); ``exclude``: a live replica."""
        running = self.running_records()
        replicas = sorted({r for r in running.values() if r != exclude})
        if not replicas:
            return []
        pipe = self.redis.pipeline(transaction=False)
        for replica in replicas:
            pipe.exists(self.lease_key(replica))
        held = dict(zip(replicas, self._call("reading replica leases", pipe.execute), strict=True))
        return [(kind, ident, replica) for (kind, ident), replica in sorted(running.items())
                if replica != exclude and not held[replica]]

    def mark_interrupted(self, kind: str, ident: str, replica: str, reason: str) -> dict | None:
        """End a record ``replica`` left running: status ``interrupted`` with ``reason``.
        Only if it is still running on that replica (atomic); returns the record
        written, else ``None`` (and drops a stale index entry)."""
        doc = self.get(kind, ident)
        if doc is not None and doc.get("status") == "running" and doc.get("replica") == replica:
            ended = {**doc, "status": "interrupted", "reason": reason, "finished_at": now(), "updated_at": now()}
            if self.replace_if(kind, ident, {"status": "running", "replica": replica}, ended):
                return ended
            return None
        field = f"{kind}:{ident}"

        def drop_stale(pipe) -> None:
            if (pipe.hget(self.running_key, field) or b"").decode() == replica:
                pipe.multi()
                pipe.hdel(self.running_key, field)

        self._call("dropping a stale running entry", self.redis.transaction, drop_stale, self.running_key)
        return None

    def records(self, kind: str) -> list[dict]:
        """Every stored record of ``kind`` (``episode`` or ``evaluation``), in no order (the
        episode viewer lists them)."""
        prefix = self.record_key(kind, "")
        keys = [k for k in self._scan(f"{prefix}*", f"listing {kind} records")
                if ":" not in k[len(prefix):]]  # not an episode's frames hash
        docs: list[dict] = []
        for start in range(0, len(keys), 500):
            for raw in self._call(f"reading {kind} records", self.redis.mget, keys[start:start + 500]):
                if raw is None:
                    continue  # expired between the listing and the read
                try:
                    docs.append(json.loads(raw))
                except (json.JSONDecodeError, TypeError):
                    logger.warning("a %s record in Redis is not JSON; skipped", kind)
        return docs

    # --- housekeeping -------------------------------------------------------

    def _scan(self, match: str, what: str) -> list[str]:
        found = self._call(what, lambda: list(self.redis.scan_iter(match=match, count=500)))
        return [key.decode() if isinstance(key, bytes) else key for key in found]

    def keys(self) -> list[str]:
        """Every key under this store's prefix."""
        return self._scan(f"{self.prefix}:*", "listing keys")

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

    def png(self, name: str) -> bytes | None:
        """A frame as the PNG bytes stored."""
        return self.store._call("reading a frame", self.store.redis.hget, self.key, name)

    def get(self, name: str) -> ImagePayload | None:
        png = self.png(name)
        return None if png is None else png_bytes_to_payload(png)

    def names(self) -> list[str]:
        return sorted(n.decode() for n in self.store._call("listing frames", self.store.redis.hkeys, self.key))


__all__ = [
    "DEFAULT_PREFIX", "KINDS", "EpisodeStore", "RedisFrames", "StoreUnavailable", "new_id", "now", "redacted_url",
]
