"""The state token codec (services/sim_worker/assembly/state.py): exact round trips,
and every malformed token refused with a StateTokenError that says why. Pure: no
MuJoCo, no HTTP."""

from __future__ import annotations

import base64
import json
import pickle
import struct

import numpy as np
import pytest

from services.sim_worker.assembly import state as state_mod
from services.sim_worker.assembly.state import (
    MAGIC,
    STATE_VERSION,
    EnvState,
    StateTokenError,
    decode_state,
    encode_state,
    text_to_token,
    token_to_text,
)

FINGERPRINT = "0123456789abcdef"


def make_state(n_pieces: int = 3, physics_size: int = 57) -> EnvState:
    values = np.random.default_rng(42)
    physics = values.normal(size=physics_size)
    # Values a float codec must keep bit-exactly.
    physics[:6] = [0.0, -0.0, np.finfo(float).tiny, 5e-324, np.finfo(float).max, 1 / 3]
    rng = np.random.default_rng(2024)
    rng.integers(0, 2**32, dtype=np.uint32, size=1)  # leaves a buffered uint32 (has_uint32 == 1)
    rng_state = rng.bit_generator.state
    assert rng_state["has_uint32"] == 1 and rng_state["state"]["state"] > 2**64  # a real 128-bit integer
    return EnvState(
        fingerprint=FINGERPRINT,
        physics=physics,
        welds=values.normal(size=(n_pieces, 7)),
        homes=values.normal(size=(n_pieces, 3)),
        held=1,
        step=17,
        init_seed=123456,
        rng=rng_state,
        gripper_open=0.0123456789,
    )


@pytest.fixture
def state() -> EnvState:
    return make_state()


@pytest.fixture
def blob(state) -> bytes:
    return encode_state(state)


def split(blob: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack_from("<I", blob, len(MAGIC))
    start = len(MAGIC) + 4
    return json.loads(blob[start : start + n]), blob[start + n :]


def join(header: dict, body: bytes) -> bytes:
    head = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + body


# --------------------------------------------------------------------------- round trip


def test_round_trip_is_exact(state, blob):
    out = decode_state(blob, FINGERPRINT)
    for name in ("physics", "welds", "homes"):
        original, decoded = getattr(state, name), getattr(out, name)
        assert decoded.shape == original.shape
        assert decoded.dtype == np.float64
        assert decoded.tobytes() == original.astype("<f8").tobytes(), name  # bit-exact, -0.0 included
    assert out.fingerprint == state.fingerprint
    assert (out.held, out.step, out.init_seed) == (1, 17, 123456)
    assert out.gripper_open == state.gripper_open
    assert out.rng["state"]["state"] == state.rng["state"]["state"]
    assert out.rng["state"]["inc"] == state.rng["state"]["inc"]
    assert out.rng["has_uint32"] == state.rng["has_uint32"] == 1
    assert out.rng["uinteger"] == state.rng["uinteger"]
    assert out.rng == state.rng


def test_decoded_rng_continues_the_same_stream(state, blob):
    original = np.random.default_rng()
    original.bit_generator.state = state.rng
    restored = np.random.default_rng()
    restored.bit_generator.state = decode_state(blob).rng
    assert original.integers(0, 2**32, dtype=np.uint32, size=5).tolist() == restored.integers(
        0, 2**32, dtype=np.uint32, size=5
    ).tolist()
    assert original.random(8).tolist() == restored.random(8).tolist()


def test_encoding_is_canonical(blob):
    assert encode_state(decode_state(blob)) == blob
    assert encode_state(make_state()) == blob


def test_no_piece_held_and_empty_arrays_round_trip():
    st = make_state(n_pieces=2)
    st.held = -1
    st.physics = np.zeros(0)
    out = decode_state(encode_state(st))
    assert out.held == -1 and out.physics.shape == (0,)


def test_text_helpers_round_trip(blob):
    text = token_to_text(blob)
    assert text.isascii()
    assert text_to_token(text) == blob


@pytest.mark.parametrize("text", ["not base64!!", "abc", "é" * 8, "QUJD\nRA=="])
def test_text_that_is_not_base64_is_refused(text):
    with pytest.raises(StateTokenError, match="base64"):
        text_to_token(text)


# --------------------------------------------------------------------------- refusals


def test_wrong_magic(blob):
    with pytest.raises(StateTokenError, match="magic"):
        decode_state(b"XXXX" + blob[4:])
    with pytest.raises(StateTokenError, match="magic"):
        decode_state(b"")


def test_wrong_version(blob):
    header, body = split(blob)
    header["version"] = STATE_VERSION + 1
    with pytest.raises(StateTokenError, match=rf"version {STATE_VERSION + 1} is not supported"):
        decode_state(join(header, body))


def test_truncated_in_the_arrays(blob):
    with pytest.raises(StateTokenError, match="truncated"):
        decode_state(blob[:-8])


def test_every_prefix_is_refused_with_a_state_token_error(blob):
    """Cut anywhere (magic, header length, header, arrays): a StateTokenError, never another exception."""
    for cut in range(len(blob)):
        with pytest.raises(StateTokenError) as info:
            decode_state(blob[:cut])
        assert str(info.value), cut


def test_trailing_bytes(blob):
    with pytest.raises(StateTokenError, match="1 unexpected trailing bytes"):
        decode_state(blob + b"\x00")
    with pytest.raises(StateTokenError, match="trailing"):
        decode_state(blob + blob)


def test_fingerprint_mismatch(blob):
    assert decode_state(blob, FINGERPRINT).fingerprint == FINGERPRINT
    with pytest.raises(StateTokenError, match="belongs to task 0123456789abcdef, not to this task"):
        decode_state(blob, "fedcba9876543210")


@pytest.mark.parametrize(
    "mutate",
    [
        lambda h: h.pop("rng"),
        lambda h: h.pop("shapes"),
        lambda h: h["shapes"].pop("welds"),
        lambda h: h.__setitem__("held", "one"),
        lambda h: h.__setitem__("rng", None),
        lambda h: h["rng"].__setitem__("state", "not hex"),
        lambda h: h.__setitem__("shapes", []),
    ],
    ids=["no-rng", "no-shapes", "no-welds-shape", "held-not-int", "rng-null", "rng-not-hex", "shapes-list"],
)
def test_malformed_header_fields(blob, mutate):
    header, body = split(blob)
    mutate(header)
    with pytest.raises(StateTokenError, match="malformed"):
        decode_state(join(header, body))


@pytest.mark.parametrize(
    "raw",
    [
        MAGIC + struct.pack("<I", 2) + b"[]",
        MAGIC + struct.pack("<I", 4) + b"null",
        MAGIC + struct.pack("<I", 2) + b"\xff\xfe",
        MAGIC + b"\xff\xff\xff\xff{}",
        MAGIC + b"\x01",
    ],
    ids=["header-list", "header-null", "header-not-utf8", "header-length-huge", "header-length-short"],
)
def test_malformed_header_bytes(raw):
    with pytest.raises(StateTokenError, match="malformed"):
        decode_state(raw)


def test_arrays_larger_than_the_token_are_refused(blob):
    header, body = split(blob)
    header["shapes"]["physics"] = [10**9]
    with pytest.raises(StateTokenError, match="truncated"):
        decode_state(join(header, body))


# --------------------------------------------------------------------------- never pickle


def test_pickled_objects_are_refused(state):
    for obj in (state, {"physics": [1.0]}, [1, 2, 3]):
        for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
            with pytest.raises(StateTokenError):
                decode_state(pickle.dumps(obj, protocol=protocol))


def test_pickle_behind_the_magic_is_refused(state):
    payload = pickle.dumps(state)
    for raw in (MAGIC + payload, MAGIC + struct.pack("<I", len(payload)) + payload):
        with pytest.raises(StateTokenError):
            decode_state(raw)


def test_decode_never_unpickles(monkeypatch, blob, state):
    def forbidden(*args, **kwargs):
        raise AssertionError("decode_state used pickle")

    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "Unpickler", forbidden)
    monkeypatch.setattr(np, "load", forbidden)
    assert decode_state(blob).step == state.step
    with pytest.raises(StateTokenError):
        decode_state(MAGIC + base64.b64decode(base64.b64encode(b"\x80\x05\x95")))
    assert not hasattr(state_mod, "pickle")


# ------------------------------------------------------------------ signed tokens

KEY = b"fleet-key"


def test_a_signed_token_round_trips_and_unsigned_edited_or_foreign_ones_are_refused(state, blob):
    signed = token_to_text(blob, KEY)
    assert signed.startswith(token_to_text(blob) + ".") and text_to_token(signed, KEY) == blob
    with pytest.raises(StateTokenError, match="not signed.*REFLECTVLM_SIM_STATE_KEY"):
        text_to_token(token_to_text(blob), KEY)
    edited = make_state()
    edited.physics[7] = 1e300  # a finite value the codec alone takes: only the signature refuses it
    forged = token_to_text(encode_state(edited)) + "." + signed.partition(".")[2]
    assert decode_state(text_to_token(forged)).physics[7] == 1e300  # unsigned workers cannot tell
    with pytest.raises(StateTokenError, match="signature does not match"):
        text_to_token(forged, KEY)
    with pytest.raises(StateTokenError, match="signature does not match"):
        text_to_token(signed, b"another-key")
    with pytest.raises(StateTokenError, match="signature does not match"):
        text_to_token(signed[:-2] + ("AA" if not signed.endswith("AA") else "BB"), KEY)
