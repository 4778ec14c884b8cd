"""The state token: the whole environment state as versioned bytes (never pickle).

Layout: ``MAGIC`` (4 bytes) | header length (uint32, little endian) | header (UTF-8
JSON, sorted keys) | float64 arrays named in the header, in order, little endian.
The header carries the task fingerprint so a token cannot be replayed against
another board, and the array sizes so a truncated or foreign token is refused.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import struct
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"RVS\x01"
STATE_VERSION = 1
# The largest seed (board seed and init_seed) the simulator takes: the token carries
# init_seed as a signed 64-bit integer and goal-render shards store both seeds as
# int64. The wire schema (TaskSpec, ResetRequest) refuses larger seeds up front.
MAX_SEED = 2**63 - 1
_ARRAYS = ("physics", "welds", "homes")


class StateTokenError(ValueError):
    """A token that is malformed or belongs to another task."""


@dataclass
class EnvState:
    """Everything needed to continue an episode bit-exactly."""

    fingerprint: str
    physics: np.ndarray  # mj_getState(mjSTATE_INTEGRATION)
    welds: np.ndarray  # (n_pieces, 7): relative pose rows of the grasp welds (model data)
    homes: np.ndarray  # (n_pieces, 3): table spot (x, y, yaw) each piece is put down on
    held: int = -1  # index of the piece in the gripper, -1 when empty
    step: int = 0
    init_seed: int = 0
    rng: dict = field(default_factory=dict)  # numpy PCG64 bit generator state
    gripper_open: float = 0.08


def encode_state(state: EnvState) -> bytes:
    arrays = {name: np.ascontiguousarray(getattr(state, name), dtype="<f8") for name in _ARRAYS}
    header = {
        "version": STATE_VERSION,
        "fingerprint": state.fingerprint,
        "held": state.held,
        "step": state.step,
        "init_seed": state.init_seed,
        "gripper_open": state.gripper_open,
        "rng": {  # 128-bit integers as hex so JSON keeps them exactly
            "state": format(state.rng["state"]["state"], "x"),
            "inc": format(state.rng["state"]["inc"], "x"),
            "has_uint32": state.rng["has_uint32"],
            "uinteger": state.rng["uinteger"],
        },
        "shapes": {name: list(a.shape) for name, a in arrays.items()},
    }
    head = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + b"".join(a.tobytes() for a in arrays.values())


def decode_state(blob: bytes, fingerprint: str | None = None) -> EnvState:
    if not blob.startswith(MAGIC):
        raise StateTokenError(
            f"state token does not start with the expected magic {MAGIC!r} (got {blob[:4]!r}); "
            "pass the 'state' returned by the previous /v1/reset, /v1/step or /v1/rollout"
        )
    try:
        (head_len,) = struct.unpack_from("<I", blob, len(MAGIC))
        start = len(MAGIC) + 4
        header = json.loads(blob[start : start + head_len])
        if type(header["version"]) is not int or header["version"] != STATE_VERSION:
            raise StateTokenError(
                f"state token version {header['version']} is not supported (expected {STATE_VERSION})"
            )
        offset = start + head_len
        arrays = {}
        for name in _ARRAYS:
            shape = tuple(header["shapes"][name])
            count = int(np.prod(shape))
            end = offset + 8 * count
            if end > len(blob):
                raise StateTokenError(f"state token is truncated: array {name!r} needs {8 * count} bytes")
            arrays[name] = np.frombuffer(blob, dtype="<f8", count=count, offset=offset).reshape(shape).copy()
            offset = end
        for name, array in arrays.items():
            if not np.all(np.isfinite(array)):
                raise StateTokenError(f"state token array {name!r} holds non-finite values")
        if offset != len(blob):
            raise StateTokenError(f"state token has {len(blob) - offset} unexpected trailing bytes")
        rng = header["rng"]
        _check_header(header)
        state = EnvState(
            fingerprint=header["fingerprint"],
            held=int(header["held"]),
            step=int(header["step"]),
            init_seed=int(header["init_seed"]),
            gripper_open=float(header["gripper_open"]),
            rng={
                "bit_generator": "PCG64",
                "state": {"state": int(rng["state"], 16), "inc": int(rng["inc"], 16)},
                "has_uint32": int(rng["has_uint32"]),
                "uinteger": int(rng["uinteger"]),
            },
            **arrays,
        )
    except StateTokenError:
        raise
    except (KeyError, TypeError, ValueError, struct.error) as exc:
        raise StateTokenError(f"state token is malformed: {exc}") from exc
    if fingerprint is not None and state.fingerprint != fingerprint:
        raise StateTokenError(
            f"state token belongs to task {state.fingerprint}, not to this task ({fingerprint}); "
            "send the same task spec that produced the token"
        )
    return state


def _check_header(header: dict) -> None:
    """Types and ranges, so a tampered token is refused here and never reaches MuJoCo."""
    def integer(name: str, value, low: int, high: int) -> None:
        if type(value) is not int or not low <= value <= high:
            raise StateTokenError(
                f"state token is malformed: field {name!r} must be an integer in [{low}, {high}], got {value!r}"
            )

    integer("held", header["held"], -1, 255)
    integer("step", header["step"], 0, 2**31)
    integer("init_seed", header["init_seed"], 0, MAX_SEED)
    rng = header["rng"]
    integer("rng.has_uint32", rng["has_uint32"], 0, 1)
    integer("rng.uinteger", rng["uinteger"], 0, 2**32 - 1)
    for name in ("state", "inc"):
        value = rng[name]
        if not isinstance(value, str) or not 0 < len(value) <= 32 or any(c not in "0123456789abcdef" for c in value):
            raise StateTokenError(
                f"state token is malformed: field 'rng.{name}' must be a 128-bit hex number, got {value!r}"
            )
    opening = header["gripper_open"]
    if type(opening) not in (int, float) or not 0 <= opening <= 1:
        raise StateTokenError(
            f"state token is malformed: field 'gripper_open' must be a width in metres, got {opening!r}"
        )


def _signature(key: bytes, blob: bytes) -> str:
    return base64.urlsafe_b64encode(hmac.new(key, blob, hashlib.sha256).digest()).decode("ascii").rstrip("=")


def token_to_text(blob: bytes, key: bytes | None = None) -> str:
    """The token as text: base64, and with ``key`` a ``.``-separated HMAC-SHA256 of the bytes."""
    text = base64.b64encode(blob).decode("ascii")
    return text if key is None else f"{text}.{_signature(key, blob)}"


def text_to_token(text: str, key: bytes | None = None) -> bytes:
    """The token's bytes. With ``key`` the token must carry that key's signature: an
    unsigned, edited or foreign token is refused before anything reads it."""
    body, dot, signature = text.partition(".")
    if key is not None and not dot:
        raise StateTokenError("state token is not signed, and this sim worker takes only tokens signed with its "
                              "key (REFLECTVLM_SIM_STATE_KEY): pass the 'state' a worker of this fleet returned")
    try:
        blob = base64.b64decode(body.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError) as exc:
        raise StateTokenError(f"state token is not valid base64: {exc}") from exc
    if key is not None and not hmac.compare_digest(signature.encode("ascii", "replace"),
                                                   _signature(key, blob).encode("ascii")):
        raise StateTokenError("state token signature does not match: the token was edited, or signed with "
                              "another key than this worker's (REFLECTVLM_SIM_STATE_KEY)")
    return blob
