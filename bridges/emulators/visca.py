"""A Sony VISCA pan-tilt camera, on a pty (serial) or on UDP with the VISCA-over-IP header.

Run::

    python -m bridges.emulators.visca --pty              # prints the pty path
    python -m bridges.emulators.visca --udp-port 52381   # prints host:port

What it does (Sony VISCA documentation, as summarised in
``bridges/drivers/visca_codec.py``):

- ``8x 01 06 02 VV WW 0Y0Y0Y0Y 0Z0Z0Z0Z FF`` (absolute pan-tilt): records the
  target in :attr:`ViscaEmulator.commands`, answers ACK ``y0 41 FF``, moves
  toward it at ``VV/0x18`` (``WW/0x17``) of ``max_counts_per_s``, and sends
  the completion ``y0 51 FF`` on arrival. A new command replaces the one
  running. Targets are clamped to the EVI-D70 range (pan +-0x08DB, tilt
  -0x0190..+0x04B0). ``8x 01 06 04 FF`` (home) goes to (0, 0).
- ``8x 09 06 12 FF`` (pan-tilt inquiry): ``y0 50 0p0p0p0p 0t0t0t0t FF``.
- anything else addressed to it: syntax error ``y0 60 02 FF``; a message
  longer than 16 bytes: ``y0 60 01 FF``.
- over UDP: datagrams carry the 8-byte header (type, length, sequence);
  control ``0x0200`` payload ``01`` resets the sequence and is answered
  ``0x0201`` payload ``01``; commands (``0x0100``) and inquiries (``0x0110``,
  or ``0x0100`` as some libraries send them) are answered with ``0x0111``
  replies carrying the request's sequence number (the completion too); a
  datagram whose header does not match its length gets the control reply
  ``0F 02`` (message abnormality).

Fault knobs (attributes, set them any time): ``mute`` (receive and record,
never answer), ``garbage`` (bytes sent before every reply: on serial in the
same stream, over IP as a datagram of their own), :meth:`send_garbage` (once,
unsolicited), ``error_code`` with ``error_on`` (``"command"`` or
``"inquiry"``: answer ``y0 6z ee FF`` instead of the ACK or the position;
nothing is recorded as executed), ``wrong_length`` (inquiry replies one nibble
short).
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import struct
import threading
import time
from typing import Literal

from bridges.emulators.base import Emulator

MAX_SPEED_PAN = 0x18
MAX_SPEED_TILT = 0x17
PAN_LIMIT = 0x08DB
TILT_MIN, TILT_MAX = -0x0190, 0x04B0
HEADER = struct.Struct(">HHI")


def _nib(value: int) -> bytes:
    u = value & 0xFFFF
    return bytes((u >> 12 & 0xF, u >> 8 & 0xF, u >> 4 & 0xF, u & 0xF))


def _signed(data: bytes) -> int:
    u = 0
    for b in data:
        u = (u << 4) | (b & 0x0F)
    return u - 0x10000 if u & 0x8000 else u


class ViscaEmulator(Emulator):
    """A VISCA head served on a pty (``transport="pty"``) or UDP 127.0.0.1 (``"udp"``).

    ``ViscaEmulator("pty")`` / ``ViscaEmulator("udp", udp_port=0)`` (0: a free
    port), then :meth:`start` (or ``with``); :attr:`link` is the string to give
    the driver (the pty path, or ``udp:127.0.0.1:PORT``). ``address`` is the
    camera address (1), ``max_counts_per_s`` the full-speed rate (4000 counts/s).
    """

    def __init__(
        self,
        transport: Literal["pty", "udp"] = "pty",
        *,
        udp_port: int = 0,
        host: str = "127.0.0.1",
        address: int = 1,
        max_counts_per_s: float = 4000.0,
        pan: int = 0,
        tilt: int = 0,
    ) -> None:
        if transport not in ("pty", "udp"):
            raise ValueError(f"transport must be 'pty' or 'udp', got {transport!r}")
        self.transport = transport
        self.address = address
        self.max_counts_per_s = max_counts_per_s
        self.host = host
        self._udp_port = udp_port
        # fault knobs
        self.mute = False
        self.garbage: bytes | None = None
        self.error_code: int | None = None
        self.error_on: Literal["command", "inquiry"] = "command"
        self.wrong_length = False
        # device state (guarded by _lock)
        self._lock = threading.Lock()
        self._pos = [float(pan), float(tilt)]
        self._target = [float(pan), float(tilt)]
        self._rate = [0.0, 0.0]
        self._moving_seq: int | None = None  # the running command (its IP sequence number)
        self._commands: list[tuple[int, int]] = []
        self.homes = 0
        self.inquiries = 0
        self.resets = 0
        self.received = 0
        # transport
        self._peer: tuple[str, int] | None = None
        super().__init__()
        self._rx = bytearray()
        self._oneoff: list[bytes] = []

    # ------------------------------------------------------------------ lifecycle

    thread_name = "visca-emulator"

    def _open(self) -> None:
        if self.transport == "pty":
            self._open_pty()
        else:
            self._open_udp(self.host, self._udp_port)

    def _close(self) -> None:
        self._close_pty()
        self._close_udp()

    # ------------------------------------------------------------------ properties

    @property
    def path(self) -> str:
        """The pty's device path (what the driver opens)."""
        if self._slave < 0:
            raise RuntimeError("not a started pty emulator")
        return self.pty_path

    @property
    def link(self) -> str:
        return self.path if self.transport == "pty" else f"udp:{self.host}:{self.port}"

    @property
    def commands(self) -> list[tuple[int, int]]:
        """Every absolute position command received: (pan, tilt) counts, in order."""
        with self._lock:
            return list(self._commands)

    @property
    def position(self) -> tuple[int, int]:
        """Where the head is (counts)."""
        with self._lock:
            return round(self._pos[0]), round(self._pos[1])

    def send_garbage(self, data: bytes) -> None:
        """Send ``data`` once, unsolicited (over IP: as one datagram)."""
        with self._lock:
            self._oneoff.append(bytes(data))

    # ------------------------------------------------------------------ the device

    def _reply_header(self) -> int:
        return (self.address + 8) << 4

    def _error(self, code: int, socket_no: int = 0) -> bytes:
        return bytes((self._reply_header(), 0x60 | socket_no, code, 0xFF))

    def handle(self, frame: bytes, seq: int = 0) -> list[bytes]:
        """Replies to one VISCA message (``frame`` ends with 0xFF)."""
        self.received += 1
        y0 = self._reply_header()
        if len(frame) > 16:
            return [self._error(0x01)]
        if len(frame) < 3 or frame[0] not in (0x80 | self.address, 0x88):
            return []  # not for this camera
        body = frame[1:-1]
        if body[:3] == b"\x01\x06\x02" and len(body) == 13:
            pan, tilt = _signed(body[5:9]), _signed(body[9:13])
            vv, ww = body[3], body[4]
            with self._lock:
                self._commands.append((pan, tilt))
            if self.error_on == "command" and self.error_code is not None:
                code = self.error_code
                return [self._error(code, 0 if code in (1, 2, 3) else 1)]
            if not (1 <= vv <= MAX_SPEED_PAN and 1 <= ww <= MAX_SPEED_TILT):
                return [self._error(0x02)]
            self._go(pan, tilt, vv / MAX_SPEED_PAN, ww / MAX_SPEED_TILT, seq)
            return [bytes((y0, 0x41, 0xFF))]
        if body == b"\x01\x06\x04":
            self.homes += 1
            if self.error_on == "command" and self.error_code is not None:
                return [self._error(self.error_code, 1)]
            self._go(0, 0, 1.0, 1.0, seq)
            return [bytes((y0, 0x41, 0xFF))]
        if body == b"\x09\x06\x12":
            self.inquiries += 1
            if self.error_on == "inquiry" and self.error_code is not None:
                return [self._error(self.error_code)]
            p, t = self.position
            data = _nib(p) + _nib(t)
            if self.wrong_length:
                data = data[:-1]
            return [bytes((y0, 0x50)) + data + b"\xff"]
        return [self._error(0x02)]

    def _go(self, pan: int, tilt: int, fp: float, ft: float, seq: int) -> None:
        with self._lock:
            self._target = [
                float(max(-PAN_LIMIT, min(PAN_LIMIT, pan))),
                float(max(TILT_MIN, min(TILT_MAX, tilt))),
            ]
            self._rate = [fp * self.max_counts_per_s, ft * self.max_counts_per_s]
            self._moving_seq = seq

    def _step(self, dt: float) -> int | None:
        """Move; the running command's sequence number when it just completed."""
        with self._lock:
            if self._moving_seq is None:
                return None
            for i in (0, 1):
                d = self._target[i] - self._pos[i]
                step = self._rate[i] * dt
                self._pos[i] = (
                    self._target[i]
                    if abs(d) <= step
                    else self._pos[i] + step * (1 if d > 0 else -1)
                )
            if self._pos != self._target:
                return None
            seq, self._moving_seq = self._moving_seq, None
            return seq

    # ------------------------------------------------------------------ transports

    def _serve(self) -> None:
        last = time.monotonic()
        fd = self._master if self._master >= 0 else self._sock
        assert fd is not None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.005)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            done = self._step(now - last)
            last = now
            with self._lock:
                oneoff, self._oneoff = self._oneoff, []
            for data in oneoff:
                self._raw(data)
            if done is not None:
                self._out([bytes((self._reply_header(), 0x51, 0xFF))], done)
            if ready:
                try:
                    self._receive()
                except OSError:
                    continue

    def _raw(self, data: bytes) -> None:
        """Write bytes as they are (a datagram of their own over IP)."""
        try:
            if self._master >= 0:
                os.write(self._master, data)
            elif self._sock is not None and self._peer is not None:
                self._sock.sendto(data, self._peer)
        except OSError:
            pass

    def _out(self, replies: list[bytes], seq: int, ptype: int = 0x0111) -> None:
        if self.mute or not replies:
            return
        for r in replies:
            if self.garbage:
                self._raw(self.garbage)
            if self._sock is not None:
                self._raw(HEADER.pack(ptype, len(r), seq) + r)
            else:
                self._raw(r)

    def _receive(self) -> None:
        if self._master >= 0:
            self._rx += os.read(self._master, 1024)
            while (end := self._rx.find(0xFF)) >= 0:
                frame = bytes(self._rx[: end + 1])
                del self._rx[: end + 1]
                self._out(self.handle(frame), 0)
            if len(self._rx) > 64:
                self._rx.clear()
            return
        assert self._sock is not None
        data, peer = self._sock.recvfrom(2048)
        self._peer = peer
        if len(data) < HEADER.size:
            self._out([b"\x0f\x02"], 0, 0x0201)
            return
        ptype, length, seq = HEADER.unpack_from(data)
        payload = data[HEADER.size :]
        if length != len(payload):
            self._out([b"\x0f\x02"], seq, 0x0201)
            return
        if ptype == 0x0200:
            if payload == b"\x01":
                self.resets += 1
                self._out([b"\x01"], seq, 0x0201)
            else:
                self._out([b"\x0f\x02"], seq, 0x0201)
            return
        if ptype in (0x0100, 0x0110) and payload.endswith(b"\xff"):
            self._out(self.handle(payload, seq), seq)
            return
        self._out([b"\x0f\x02"], seq, 0x0201)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--pty", action="store_true", help="serve on a new pty (default)")
    g.add_argument("--udp-port", type=int, help="serve VISCA over IP on this UDP port")
    ap.add_argument("--host", default="127.0.0.1", help="UDP address to bind (127.0.0.1)")
    ap.add_argument("--address", type=int, default=1, help="camera address 1..7 (1)")
    ap.add_argument("--rate", type=float, default=4000.0, help="full-speed counts/s (4000)")
    args = ap.parse_args(argv)
    if args.udp_port is not None:
        emu = ViscaEmulator(
            "udp",
            udp_port=args.udp_port,
            host=args.host,
            address=args.address,
            max_counts_per_s=args.rate,
        )
    else:
        emu = ViscaEmulator("pty", address=args.address, max_counts_per_s=args.rate)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with emu:
        where = emu.path if emu.transport == "pty" else f"udp {emu.host}:{emu.port}"
        print(f"VISCA emulator (camera {emu.address}) listening on {where}", flush=True)
        while not stop.wait(1.0):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
