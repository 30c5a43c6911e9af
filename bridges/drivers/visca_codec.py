"""The Sony VISCA codec (pure): pan-tilt frames, replies, VISCA over IP headers, counts.

VISCA frames (one camera, address ``x`` = 1..7; the camera replies from
``y = x + 8``, so camera 1 answers with header byte ``0x90``)::

    absolute pan-tilt  8x 01 06 02 VV WW 0Y 0Y 0Y 0Y 0Z 0Z 0Z 0Z FF
    home               8x 01 06 04 FF
    pan-tilt inquiry   8x 09 06 12 FF  ->  y0 50 0p 0p 0p 0p 0t 0t 0t 0t FF
    ACK                y0 4z FF        (z: the socket the command runs in)
    completion         y0 5z FF
    error              y0 6z ee FF     (ee: 01 message length, 02 syntax,
                                        03 buffer full, 04 cancelled,
                                        05 no socket, 41 not executable)

``VV`` is the pan speed (1..0x18), ``WW`` the tilt speed (1..0x17; 0x14 is the
maximum on some models, hence the default), ``Y``/``Z`` the pan/tilt position
as a signed 16-bit count, one nibble per byte, most significant first.

A VISCA-over-IP datagram is an 8-byte big-endian header (payload type, payload
length, sequence number) and the payload. The driver (:mod:`bridges.drivers.visca`)
describes the units, signs and behavior.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Literal

VISCA_IP_PORT = 52381
TERMINATOR = 0xFF
MAX_FRAME = 16
"""Longest VISCA message (bytes, terminator included); longer runs are garbage."""

PAN_SPEED_MAX = 0x18
TILT_SPEED_MAX = 0x17

# VISCA over IP payload types
PT_COMMAND = 0x0100
PT_INQUIRY = 0x0110
PT_REPLY = 0x0111
PT_CONTROL = 0x0200
PT_CONTROL_REPLY = 0x0201
IP_HEADER = struct.Struct(">HHI")
CONTROL_RESET = b"\x01"
CONTROL_ERR_SEQUENCE = b"\x0f\x01"
CONTROL_ERR_MESSAGE = b"\x0f\x02"

ERRORS: dict[int, str] = {
    0x01: "message length",
    0x02: "syntax",
    0x03: "buffer full",
    0x04: "cancelled",
    0x05: "no socket",
    0x41: "not executable",
    0x0F01: "sequence number",  # VISCA over IP control replies 0F 01 / 0F 02
    0x0F02: "message",
}
EVI_D70_PAN_COUNTS_PER_DEG = 0x08DB / 170.0
EVI_D70_TILT_COUNTS_PER_DEG = 0x04B0 / 90.0

ReplyKind = Literal["ack", "done", "error", "position", "other"]


# --------------------------------------------------------------------------- codec


def check_address(address: int) -> None:
    """``ValueError`` unless ``address`` is a camera address, 1..7."""
    if not 1 <= address <= 7:
        raise ValueError(f"address must be in 1..7, got {address!r}")


def _nibbles(value: int) -> bytes:
    u = value & 0xFFFF
    return bytes(((u >> 12) & 0xF, (u >> 8) & 0xF, (u >> 4) & 0xF, u & 0xF))


def _from_nibbles(data: bytes) -> int | None:
    if len(data) != 4 or any(b > 0x0F for b in data):
        return None
    u = (data[0] << 12) | (data[1] << 8) | (data[2] << 4) | data[3]
    return u - 0x10000 if u & 0x8000 else u


def encode_absolute(
    address: int, pan: int, tilt: int, pan_speed: int = PAN_SPEED_MAX, tilt_speed: int = 0x14
) -> bytes:
    """``8x 01 06 02 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF``: go to (pan, tilt) counts (signed 16-bit)."""
    check_address(address)
    if not 1 <= pan_speed <= PAN_SPEED_MAX:
        raise ValueError(f"pan_speed must be in 1..0x18, got {pan_speed!r}")
    if not 1 <= tilt_speed <= TILT_SPEED_MAX:
        raise ValueError(f"tilt_speed must be in 1..0x17, got {tilt_speed!r}")
    for name, v in (("pan", pan), ("tilt", tilt)):
        if not -0x8000 <= v <= 0x7FFF:
            raise ValueError(f"{name} must be a signed 16-bit count, got {v!r}")
    return (
        bytes((0x80 | address, 0x01, 0x06, 0x02, pan_speed, tilt_speed))
        + _nibbles(pan)
        + _nibbles(tilt)
        + bytes((TERMINATOR,))
    )


def encode_home(address: int) -> bytes:
    """``8x 01 06 04 FF``: pan-tilt home (0, 0)."""
    check_address(address)
    return bytes((0x80 | address, 0x01, 0x06, 0x04, TERMINATOR))


def encode_inquiry(address: int) -> bytes:
    """``8x 09 06 12 FF``: pan-tilt position inquiry."""
    check_address(address)
    return bytes((0x80 | address, 0x09, 0x06, 0x12, TERMINATOR))


@dataclass(frozen=True, slots=True)
class Reply:
    """A decoded VISCA reply: ``kind``, the socket, the error code, the position (counts)."""

    kind: ReplyKind
    address: int
    socket: int = 0
    code: int = 0
    pan: int = 0
    tilt: int = 0

    @property
    def error(self) -> str:
        """The error's name ("syntax", ...), or ``code 0x..`` for an unknown code."""
        return ERRORS.get(self.code, f"code 0x{self.code:02x}")


def is_reply_header(byte: int) -> bool:
    """``y0`` with y = 9..F: a reply from camera 1..7."""
    return byte >= 0x90 and byte & 0x0F == 0


def decode_reply(frame: bytes) -> Reply | None:
    """Decode one reply frame (header to ``FF``); None when malformed or wrong-length.

    Only pan-tilt position inquiry replies are understood as data: any other
    ``y0 50 ...`` longer than a completion is a wrong-length reply (None).
    """
    n = len(frame)
    if n < 3 or frame[-1] != TERMINATOR or not is_reply_header(frame[0]):
        return None
    if any(b == TERMINATOR for b in frame[1:-1]):
        return None
    address = (frame[0] >> 4) - 8
    kind_nibble, socket = frame[1] >> 4, frame[1] & 0x0F
    if kind_nibble == 0x4 and n == 3:
        return Reply("ack", address, socket)
    if kind_nibble == 0x5:
        if n == 3:
            return Reply("done", address, socket)
        if n == 11 and socket == 0:
            pan, tilt = _from_nibbles(frame[2:6]), _from_nibbles(frame[6:10])
            if pan is None or tilt is None:
                return None
            return Reply("position", address, 0, pan=pan, tilt=tilt)
        return None
    if kind_nibble == 0x6 and n == 4:
        return Reply("error", address, socket, code=frame[2])
    if kind_nibble in (0x3, 0x0) and n <= 4:
        return Reply("other", address, socket)  # network change, address set, IF_Clear
    return None


class Framer:
    """Splits a byte stream into frames ending with ``0xFF``, resynchronising on garbage.

    Every returned frame starts with a reply header byte. Bytes before the last
    header byte of a frame, frames with no header and runs longer than
    :data:`MAX_FRAME` without a terminator are dropped and counted in ``garbage``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out: list[bytes] = []
        while True:
            end = self._buf.find(TERMINATOR)
            if end < 0:
                if len(self._buf) > MAX_FRAME:
                    self.garbage += 1
                    self._buf.clear()
                return out
            raw = bytes(self._buf[: end + 1])
            del self._buf[: end + 1]
            start = max((i for i, b in enumerate(raw[:-1]) if is_reply_header(b)), default=-1)
            if start < 0:
                self.garbage += 1
                continue
            if start > 0:
                self.garbage += 1
            out.append(raw[start:])


def encode_ip(payload_type: int, seq: int, payload: bytes) -> bytes:
    """A VISCA-over-IP datagram: the 8-byte header, then the payload."""
    return IP_HEADER.pack(payload_type, len(payload), seq & 0xFFFFFFFF) + payload


def decode_ip(datagram: bytes) -> tuple[int, int, bytes] | None:
    """``(payload_type, seq, payload)``, or None when the header does not match the length."""
    if len(datagram) < IP_HEADER.size:
        return None
    ptype, length, seq = IP_HEADER.unpack_from(datagram)
    payload = datagram[IP_HEADER.size :]
    if length != len(payload) or length == 0:
        return None
    return ptype, seq, payload


SEQUENCE_RESET = encode_ip(PT_CONTROL, 1, CONTROL_RESET)
"""``02 00 00 01 00 00 00 01 01``: reset the camera's sequence counter."""


def angle_to_counts(angle: float, counts_per_deg: float, sign: int) -> int:
    """Our angle (rad) -> device counts, clamped to signed 16 bits."""
    c = round(sign * math.degrees(angle) * counts_per_deg)
    return max(-0x8000, min(0x7FFF, c))


def counts_to_angle(counts: int, counts_per_deg: float, sign: int) -> float:
    """Device counts -> our angle (rad)."""
    return sign * math.radians(counts / counts_per_deg) + 0.0  # no -0.0
