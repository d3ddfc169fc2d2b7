"""Decoding and encoding many CAN payloads at once, from the DBC's own layout.

Nothing is hard-coded: bit positions, lengths, byte order, signedness, scale and
offset come from the cantools ``Signal`` objects, and the arithmetic mirrors
cantools' (``cantools.database.utils.decode_data`` / ``encode_data`` and the
conversion classes in ``cantools.database.conversion``):

* a payload is read as one little-endian integer (little-endian signals: bit
  ``start`` upwards) and one big-endian integer (big-endian signals: cantools'
  "network" bit number ``8*(start//8) + 7 - start%8`` counted from the MSB);
* scaled = raw * scale + offset (ints stay ints for integer conversions);
* raw = round((value - offset) / scale), round half to even like Python's ``round``;
* the encoded frame is the union of both integers written big-endian, unused bits 0
  (``padding=False``).

``tests/test_offline_codec.py`` checks decode and encode against cantools on random payloads and values,
for the project DBC and a DBC with big-endian, signed and offset signals.
"""
from __future__ import annotations

import numpy as np
from cantools.database.conversion import BaseConversion, IdentityConversion, LinearIntegerConversion


class Unsupported(ValueError):
    """A signal or message this vectorised codec does not handle (the caller falls back)."""


def _plain_conversion(sig):
    """The numeric conversion of a signal (choices removed), as cantools' NamedSignalConversion uses it."""
    conv = sig.conversion
    if conv.choices is None:
        return conv
    return BaseConversion.factory(scale=conv.scale, offset=conv.offset, choices=None, is_float=conv.is_float)


class SignalCodec:
    def __init__(self, sig, length_bytes: int):
        if sig.conversion.is_float:
            raise Unsupported(f"signal {sig.name}: float signals are not supported")
        if sig.length > 63 or sig.length < 1:
            raise Unsupported(f"signal {sig.name}: length {sig.length}")
        self.sig = sig
        self.name = sig.name
        self.length = sig.length
        self.signed = bool(sig.is_signed)
        self.big = sig.byte_order == "big_endian"
        self.mask = (1 << sig.length) - 1
        nbits = 8 * length_bytes
        if self.big:
            network = 8 * (sig.start // 8) + (7 - sig.start % 8)
            self.shift = nbits - network - sig.length
        else:
            self.shift = sig.start
        if self.shift < 0 or self.shift + sig.length > nbits:
            raise Unsupported(f"signal {sig.name}: outside the {length_bytes}-byte payload")
        conv = _plain_conversion(sig)
        self.kind = "identity" if isinstance(conv, IdentityConversion) else \
            "int" if isinstance(conv, LinearIntegerConversion) else "linear"
        self.scale, self.offset = conv.scale, conv.offset
        self.choices = {str(v): int(k) for k, v in (sig.choices or {}).items()}
        self.minimum, self.maximum = sig.minimum, sig.maximum

    # ------------------------------------------------------------ decode
    def raw(self, le: np.ndarray, be: np.ndarray) -> np.ndarray:
        word = be if self.big else le
        r = ((word >> np.uint64(self.shift)) & np.uint64(self.mask)).astype(np.int64)
        if self.signed:
            r = np.where(r >= (1 << (self.length - 1)), r - (1 << self.length), r)
        return r

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        """cantools' raw_to_scaled (decode_choices=False)."""
        if self.kind == "identity":
            return raw
        if self.kind == "int":
            return raw * int(self.scale) + int(self.offset)
        return raw.astype(np.float64) * self.scale + self.offset

    # ------------------------------------------------------------ encode
    def to_raw(self, value: np.ndarray) -> np.ndarray:
        """cantools' numeric_scaled_to_raw for float values: round((v - offset) / scale), half to even."""
        v = np.asarray(value, np.float64)
        if self.kind == "identity":
            return np.rint(v).astype(np.int64)
        return np.rint((v - self.offset) / self.scale).astype(np.int64)

    def near_tie(self, value: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        """Values whose raw is within ``eps`` LSB of a rounding tie (where last-bit noise could flip it)."""
        v = np.asarray(value, np.float64)
        x = v if self.kind == "identity" else (v - self.offset) / self.scale
        f = x - np.floor(x)
        return np.abs(f - 0.5) < eps

    def pack(self, raw: np.ndarray) -> np.ndarray:
        return (raw.astype(np.int64).astype(np.uint64) & np.uint64(self.mask)) << np.uint64(self.shift)


class MessageCodec:
    def __init__(self, msg):
        if msg.is_multiplexed() or getattr(msg, "is_container", False):
            raise Unsupported(f"message {msg.name}: multiplexed/container messages are not supported")
        if msg.length > 8:
            raise Unsupported(f"message {msg.name}: longer than 8 bytes")
        self.msg = msg
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.signals = {s.name: SignalCodec(s, msg.length) for s in msg.signals}

    def words(self, data: np.ndarray):
        """Little- and big-endian integers of the first ``length`` bytes of each payload (rows of ``data``)."""
        L = self.length
        d = np.zeros((len(data), 8), np.uint8)
        d[:, :L] = data[:, :L]
        le = d.view("<u8").ravel()
        be = d.view(">u8").ravel().astype(np.uint64) >> np.uint64(8 * (8 - L))
        return le.astype(np.uint64), be

    def decode_raw(self, data: np.ndarray, names=None) -> dict[str, np.ndarray]:
        le, be = self.words(data)
        return {n: self.signals[n].raw(le, be) for n in (names or self.signals)}

    def encode_raw(self, raws: dict[str, np.ndarray], n: int) -> np.ndarray:
        """Payloads (n x length uint8) from raw values of every signal (missing signals: 0).

        Little-endian signals are bits of the payload read as a little-endian integer, big-endian ones of the
        payload read as a big-endian integer; the bytes of both are OR-ed (cantools' ``packed_union``)."""
        le = np.zeros(n, np.uint64)
        be = np.zeros(n, np.uint64)
        for name, r in raws.items():
            s = self.signals[name]
            p = s.pack(np.broadcast_to(np.asarray(r, np.int64), (n,)))
            if s.big:
                be |= p
            else:
                le |= p
        L = self.length
        b_le = le.astype("<u8").view(np.uint8).reshape(n, 8)
        b_be = (be << np.uint64(8 * (8 - L))).astype(">u8").view(np.uint8).reshape(n, 8)
        return (b_le[:, :L] | b_be[:, :L]).copy()
