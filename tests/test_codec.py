"""Precompiled codecs equal cantools bit for bit: every signal of every message of every DBC."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive.codec import compile_message

DBCS = sorted((Path(__file__).parents[1] / "dbc").glob("*.dbc"))
MESSAGES = [(p.name, m) for p in DBCS for m in cantools.database.load_file(p, strict=True).messages]
IDS = [f"{dbc}:{m.name}" for dbc, m in MESSAGES]
CODECS = {id(m): compile_message(m) for _, m in MESSAGES}


def _field(sig) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _raw(sig, draw, beyond: bool = False):
    if sig.conversion.is_float:
        return draw(st.floats(width=sig.length, allow_nan=False))
    lo, hi = _field(sig)
    if beyond:
        return draw(st.one_of(st.integers(hi + 1, hi + (1 << sig.length)),
                              st.integers(lo - (1 << sig.length), lo - 1)))
    return draw(st.integers(lo, hi))


def _outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except (OverflowError, ValueError, cantools.database.EncodeError) as exc:
        return "error", type(exc).__name__


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    return a == b


def test_every_dbc_has_messages_and_every_message_is_compiled() -> None:
    assert DBCS and MESSAGES
    for _, m in MESSAGES:
        assert CODECS[id(m)].compiled or m.is_multiplexed() or m.is_container


@pytest.mark.parametrize("msg", [m for _, m in MESSAGES], ids=IDS)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_encode_of_every_raw_value_equals_cantools(msg, data) -> None:
    codec = CODECS[id(msg)]
    # each signal over the whole range of its field, as the physical value cantools decodes
    values = {s.name: s.conversion.raw_to_scaled(_raw(s, data.draw), False) for s in msg.signals}
    want = msg.encode(values, strict=False)
    assert codec.encode(values) == want
    assert codec.encode_values(*(values[k] for k in codec.names)) == want
    assert codec.encode([values[k] for k in codec.names]) == want


def _physical(sig) -> st.SearchStrategy:
    """Any number in the field's physical range (between steps too), and beyond it."""
    if sig.conversion.is_float:
        return st.floats(width=sig.length, allow_nan=False) | st.integers(-(10**6), 10**6)
    lo, hi = sorted(sig.conversion.raw_to_scaled(r, False) for r in _field(sig))
    ints = st.integers(math.floor(lo) - 2, math.ceil(hi) + 2)
    if sig.length > 52:  # a 64-bit integer field: its ends are not floats
        return ints
    span = hi - lo
    return st.floats(lo, hi) | st.floats(lo - span, hi + span) | ints


@pytest.mark.parametrize("msg", [m for _, m in MESSAGES], ids=IDS)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_encode_between_steps_and_beyond_the_field_equals_cantools(msg, data) -> None:
    codec = CODECS[id(msg)]
    values = {s.name: data.draw(_physical(s)) for s in msg.signals}
    # the same bytes, or the same refusal (a raw value beyond its field: OverflowError)
    assert _outcome(codec.encode, values) == _outcome(msg.encode, values, True, False, False)


@pytest.mark.parametrize("msg", [m for _, m in MESSAGES], ids=IDS)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_decode_of_any_payload_equals_cantools(msg, data) -> None:
    codec = CODECS[id(msg)]
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length + 2))
    want = msg.decode(payload, decode_choices=False)
    got = codec.decode(payload)
    assert list(got) == list(want)
    assert all(_same(got[k], want[k]) for k in want), (got, want)
    assert all(_same(a, want[k]) for a, k in zip(codec.decode_values(payload), codec.names,
                                                 strict=True))


def test_a_short_payload_is_refused_like_cantools() -> None:
    _, msg = MESSAGES[0]
    with pytest.raises(cantools.database.DecodeError):
        msg.decode(b"\x00" * (msg.length - 1))
    with pytest.raises(cantools.database.DecodeError, match="Wrong data size"):
        CODECS[id(msg)].decode(b"\x00" * (msg.length - 1))


def test_big_endian_signals_are_packed_like_cantools() -> None:
    """dbc/ has only Intel signals today: a Motorola message built here covers the other
    byte order (and a float signal)."""
    from cantools.database.can import Message, Signal
    from cantools.database.conversion import BaseConversion

    sigs = [Signal("A", 7, 12, "big_endian", True,
                   conversion=BaseConversion.factory(0.5, -3.0)),
            Signal("B", 11, 9, "big_endian", False),
            Signal("C", 32, 32, "little_endian", True,
                   conversion=BaseConversion.factory(1, 0, is_float=True))]
    msg = Message(0x123, "Mixed", 8, sigs, strict=True)
    codec = compile_message(msg)
    for a, b, c in ((-3.0, 0, 0.0), (1020.0, 511, -1.5e10), (-1027.0, 256, 3.25), (7.5, 3, 1e-3)):
        v = {"A": a, "B": b, "C": c}
        assert codec.encode(v) == msg.encode(v, strict=False)
        data = msg.encode(v, strict=False)
        assert all(_same(codec.decode(data)[k], x) for k, x in
                   msg.decode(data, decode_choices=False).items())


@pytest.mark.parametrize("msg", [m for _, m in MESSAGES if m.signals
                                 and not (m.is_multiplexed() or m.is_container)], ids=[
    f"{dbc}:{m.name}" for dbc, m in MESSAGES if m.signals
    and not (m.is_multiplexed() or m.is_container)])
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_the_saturating_encoder_is_cantools_on_the_values_clamped_to_the_dbc_range(
        msg, data) -> None:
    """Values up to twice their range's span beyond it: the frame is cantools' own of the
    value clamped to [minimum, maximum]."""
    from drive.protocol import saturating_encoder

    values, clamped = {}, {}
    for sig in msg.signals:
        lo, hi = sig.minimum, sig.maximum
        if lo is None or hi is None:
            v = sig.scale * _raw(sig, data.draw) + sig.offset
            values[sig.name] = clamped[sig.name] = v
            continue
        span = float(hi - lo) or 1.0
        v = data.draw(st.floats(float(lo) - 2 * span, float(hi) + 2 * span))
        values[sig.name], clamped[sig.name] = v, min(max(v, lo), hi)
    got = _outcome(saturating_encoder(msg), dict(values))
    want = _outcome(lambda v: msg.encode(v, strict=False), clamped)
    assert got == want


def test_a_built_protocol_compiles_nothing_when_it_encodes_or_decodes(monkeypatch) -> None:
    """Compiling a message's encoders costs milliseconds (the saturating ones, 2 ms in all).
    Built on the first telemetry frame (sent every tenth tick), they had fallen within a
    later host session's first ten ticks and put its set points two ticks late. A
    NodeProtocol builds them all up front."""
    from drive import protocol

    protocol.codec.cache_clear()  # as in a new process: nothing compiled by earlier tests
    protocol.saturating_encoder.cache_clear()
    proto = protocol.NodeProtocol(3)

    def compiled(*args: object) -> None:
        raise AssertionError("an encoder was compiled after the protocol was built")

    monkeypatch.setattr(protocol, "compile_message", compiled)
    monkeypatch.setattr(protocol, "compile_saturating", compiled)
    for msg in protocol.database().messages:
        values = {s.name: s.minimum if s.minimum is not None else 0 for s in msg.signals}
        data = proto.encode_saturated(msg.name, values)
        assert proto.decode(msg.name, proto.encode(msg.name, values)) is not None
        assert len(data) == msg.length
