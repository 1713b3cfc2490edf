"""Precompiled frame codecs: per message, an encoder and a decoder generated once from its
cantools definition, equal to cantools' own ``encode(..., strict=False)`` and
``decode(..., decode_choices=False)`` bit for bit (tests/test_codec.py proves it over every
signal of every DBC in dbc/).

Each signal becomes a few integer operations on the payload read as one little-endian integer
(Intel signals) or one big-endian integer (Motorola signals): a shift, a mask, the sign, and
cantools' own scaling expression; IEEE float signals go through ``struct``. A raw value beyond
its field raises OverflowError, as cantools (bitstruct) does. Values are numbers (no choice
strings). Multiplexed and container messages keep cantools' codec.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cantools.database import DecodeError
from cantools.database.can import Message, Signal
from cantools.database.conversion import IdentityConversion, LinearConversion

_FLOAT_FORMAT = {32: "f", 64: "d"}


@dataclass(frozen=True)
class Codec:
    """encode(dict) / encode_values(*values in signal order) -> bytes;
    decode(bytes) -> dict; decode_values(bytes) -> tuple in signal order."""

    message: Message
    names: tuple[str, ...]
    compiled: bool
    encode_values: Callable[..., bytes]
    decode_values: Callable[[bytes], tuple]
    encode: Callable[[Any], bytes]
    decode: Callable[[bytes], dict[str, Any]]


def _position(sig: Signal, n_bytes: int) -> int:
    """Bit position of the signal's lsb in the payload integer of its byte order."""
    if sig.byte_order == "little_endian":
        return sig.start
    msb = 8 * (sig.start // 8) + (7 - sig.start % 8)  # cantools' sequential numbering
    return 8 * n_bytes - msb - sig.length


def _to_raw(sig: Signal, k: int, env: dict[str, Any]) -> str:
    """Source of cantools' numeric_scaled_to_raw for signal k (value in v{k})."""
    conv = sig.conversion
    if isinstance(conv, IdentityConversion):
        return f"v{k}" if conv.is_float else f"round(v{k})"
    if isinstance(conv, LinearConversion):
        env[f"o{k}"], env[f"s{k}"] = conv.offset, conv.scale
        return f"(v{k} - o{k}) / s{k}" if conv.is_float else f"round((v{k} - o{k}) / s{k})"
    env[f"c{k}"] = conv.numeric_scaled_to_raw  # integer or named conversions: cantools' own
    return f"c{k}(v{k})"


def _to_scaled(sig: Signal, k: int, env: dict[str, Any]) -> str:
    """Source of cantools' raw_to_scaled for signal k (raw in r{k})."""
    conv = sig.conversion
    if isinstance(conv, IdentityConversion):
        return f"r{k}"
    env[f"o{k}"], env[f"s{k}"] = conv.offset, conv.scale
    return f"r{k} * s{k} + o{k}"


def _generate(msg: Message) -> dict[str, Any]:
    """encode_values, encode (from a dict), decode_values and decode, as Python source."""
    n = msg.length
    sigs = msg.signals
    big = any(s.byte_order == "big_endian" for s in sigs)
    env: dict[str, Any] = {"struct": struct, "DecodeError": DecodeError}
    args = ", ".join(f"v{k}" for k in range(len(sigs)))
    enc = [f"def encode_values({args}):", "    L = 0", "    B = 0"]
    dec = ["def _decode(data):", f"    if len(data) != {n}:",
           f"        if len(data) < {n}:",
           f"            raise DecodeError('Wrong data size: ' + str(len(data)) + "
           f"' instead of {n} bytes')",
           f"        data = data[:{n}]",
           "    L = int.from_bytes(data, 'little')"]
    if big:
        dec.append("    B = int.from_bytes(data, 'big')")
    for k, sig in enumerate(sigs):
        word = "L" if sig.byte_order == "little_endian" else "B"
        pos, width, mask = _position(sig, n), sig.length, (1 << sig.length) - 1
        if sig.conversion.is_float:
            fmt = "<" + _FLOAT_FORMAT[width]
            enc.append(f"    r{k} = int.from_bytes(struct.pack({fmt!r}, {_to_raw(sig, k, env)}),"
                       " 'little')")
            dec.append(f"    r{k} = struct.unpack({fmt!r}, (({word} >> {pos}) & {mask})"
                       f".to_bytes({width // 8}, 'little'))[0]")
        else:
            lo, hi = (-(1 << (width - 1)), (1 << (width - 1)) - 1) if sig.is_signed else \
                (0, mask)
            kind = "Signed" if sig.is_signed else "Unsigned"
            enc += [f"    r{k} = {_to_raw(sig, k, env)}",
                    f"    if not {lo} <= r{k} <= {hi}:",
                    f"        raise OverflowError(f'{kind} integer value {{r{k}}} out of range.')"]
            dec.append(f"    r{k} = ({word} >> {pos}) & {mask}")
            if sig.is_signed:
                dec.append(f"    if r{k} & {1 << (width - 1)}: r{k} -= {1 << width}")
        enc.append(f"    {word} |= (r{k} & {mask}) << {pos}")
        dec.append(f"    r{k} = {_to_scaled(sig, k, env)}")
    merged = f"(L | int.from_bytes(B.to_bytes({n}, 'big'), 'little'))" if big else "L"
    enc.append(f"    return {merged}.to_bytes({n}, 'little')")
    body = dec[1:]
    rs = "".join(f"r{k}, " for k in range(len(sigs)))
    names = [s.name for s in sigs]
    src = [*enc, "", "def decode_values(data):", *body, f"    return ({rs})", "",
           "def decode(data):", *body,
           "    return {" + ", ".join(f"{nm!r}: r{k}" for k, nm in enumerate(names)) + "}", "",
           "def encode(values):",
           "    if isinstance(values, dict):",
           f"        return encode_values({', '.join(f'values[{nm!r}]' for nm in names)})",
           "    return encode_values(*values)"]
    exec(compile("\n".join(src), f"<codec {msg.name}>", "exec"), env)
    return env


def compile_message(msg: Message) -> Codec:
    """The precompiled codec of ``msg`` (cantools' own for multiplexed or container frames)."""
    names = tuple(s.name for s in msg.signals)
    if msg.is_multiplexed() or msg.is_container:
        def enc_values(*values: Any) -> bytes:
            return msg.encode(dict(zip(names, values, strict=True)), strict=False)

        def dec_values(data: bytes) -> tuple:
            d = msg.decode(data, decode_choices=False)
            return tuple(d.get(k) for k in names)

        return Codec(msg, names, False, enc_values, dec_values,
                     lambda v: msg.encode(v if isinstance(v, dict) else
                                          dict(zip(names, v, strict=True)), strict=False),
                     lambda data: msg.decode(data, decode_choices=False))
    f = _generate(msg)
    return Codec(msg, names, True, f["encode_values"], f["decode_values"], f["encode"],
                 f["decode"])


def compile_saturating(msg: Message, encode_values: Callable[..., bytes]
                       ) -> Callable[[dict[str, Any]], bytes]:
    """An encoder of ``msg`` from a dict that first clamps every value with a DBC range to
    that range (a NaN passes, for ``encode_values`` to refuse), generated once."""
    env: dict[str, Any] = {"encode_values": encode_values}
    src = ["def encode(signals):"]
    for k, sig in enumerate(msg.signals):
        src.append(f"    v{k} = signals[{sig.name!r}]")
        if sig.minimum is not None and sig.maximum is not None:
            env[f"lo{k}"], env[f"hi{k}"] = sig.minimum, sig.maximum  # exact: a 64-bit field
            src.append(f"    v{k} = lo{k} if v{k} < lo{k} else hi{k} if v{k} > hi{k} else v{k}")
    src.append("    return encode_values(" + ", ".join(f"v{k}" for k in
                                                  range(len(msg.signals))) + ")")
    exec(compile("\n".join(src), f"<saturating {msg.name}>", "exec"), env)
    return env["encode"]
