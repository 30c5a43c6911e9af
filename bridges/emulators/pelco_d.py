"""A Pelco-D head emulator: absolute positioning and position queries on a pty and UDP.

It follows the Pelco-D frame layout as summarised in
``/work/shared/design/wave2.md`` C.2, independently of :mod:`bridges.drivers.pelco_d`:
7-byte frames ``FF addr cmd1 cmd2 data1 data2 sum``, the sum being that of
bytes 2..6 mod 256. It obeys frames for its ``address`` with a good checksum
(others are ignored, as on an RS-485 bus): ``0x4B`` / ``0x4D`` set pan / tilt
(hundredths of a degree, 0..35999), ``0x51`` / ``0x53`` query pan / tilt
(answered ``0x59`` / ``0x5B``), the all-zero stop command (the head holds).
With ``ack=True`` every command that is not a query also gets the 4-byte general
reply ``FF addr 00 sum``.

The head counts pan clockwise seen from above (``pan_cw``, degrees 0..360)
and tilt in physical degrees, positive down (``tilt_down``), moving toward
its targets at ``pan_speed`` / ``tilt_speed`` (deg/s) and clipping tilt to
``tilt_limits``. ``tilt_encoding`` is how it reads and writes tilt on the wire:
``"down_positive"`` (down d = 100 d, up u = 36000 - 100 u) or
``"up_positive"`` (the reverse).

It serves a pty (``pty_path``: open it as a serial port) and, when
``udp_port`` is not None, UDP on 127.0.0.1 (``udp_link``), answering the sender
of each datagram. Fault knobs (attributes, settable while it runs): ``mute``
(no answers), ``garble`` (the next N answers replaced by garbage bytes),
``bad_checksum`` (the next N answers with a wrong checksum), and
:meth:`inject` (raw bytes now, on the pty and to the last UDP peer). Records:
``commands`` (every position command obeyed, as ``("pan" | "tilt", value)``)
and ``frames`` (every good frame addressed to it).

Standalone: ``python -m bridges.emulators.pelco_d --udp-port 6000``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence

from bridges.emulators.base import Emulator

GARBAGE = bytes((0x00, 0x13, 0x59, 0x7E, 0xFE, 0x42, 0x01, 0x00, 0x5B))
"""What a garbled answer is replaced by (no 0xFF in it)."""
ENCODINGS = ("down_positive", "up_positive")


def _sum(body: bytes | bytearray) -> int:
    return sum(body) % 256


class PelcoDEmulator(Emulator):
    """One emulated Pelco-D head on a pty and (optionally) UDP 127.0.0.1.

    ``udp_port``: None (no UDP), 0 (a free port) or a port number. Start with
    :meth:`start` (or ``with``), stop with :meth:`stop`.
    """

    def __init__(
        self,
        *,
        address: int = 1,
        udp_port: int | None = None,
        tilt_encoding: str = "down_positive",
        pan_speed: float = 120.0,
        tilt_speed: float = 90.0,
        tilt_limits: tuple[float, float] = (-90.0, 90.0),
        ack: bool = False,
    ) -> None:
        if tilt_encoding not in ENCODINGS:
            raise ValueError(f"tilt_encoding must be one of {ENCODINGS}, got {tilt_encoding!r}")
        self.address = address
        self.tilt_encoding = tilt_encoding
        self.pan_speed = pan_speed
        self.tilt_speed = tilt_speed
        self.tilt_limits = tilt_limits
        self.ack = ack
        # fault knobs
        self.mute = False
        self.garble = 0
        self.bad_checksum = 0
        # the head: pan clockwise 0..360, tilt positive down (degrees)
        self._lock = threading.Lock()
        self._pan = 0.0
        self._tilt = 0.0
        self._pan_target = 0.0
        self._tilt_target = 0.0
        self._commands: list[tuple[str, int]] = []
        self._frames: list[bytes] = []
        self._requested_udp = udp_port
        super().__init__()
        self._udp: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._inbuf = bytearray()

    # ------------------------------------------------------------------ life cycle

    thread_name = "pelco-d-emulator"

    def _open(self) -> None:
        """Open the pty (and the UDP socket)."""
        self._open_pty()
        if self._requested_udp is not None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", self._requested_udp))
            s.setblocking(False)
            self._udp = s

    def _close(self) -> None:
        """Close the pty and the socket."""
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        self._close_pty()

    # ------------------------------------------------------------------ for tests

    @property
    def udp_port(self) -> int:
        if self._udp is None:
            raise RuntimeError("no UDP socket (udp_port=None, or not started)")
        return int(self._udp.getsockname()[1])

    @property
    def udp_link(self) -> str:
        """``udp:127.0.0.1:<port>``, the driver's link string."""
        return f"udp:127.0.0.1:{self.udp_port}"

    @property
    def commands(self) -> list[tuple[str, int]]:
        """Every position command obeyed: ``("pan" | "tilt", wire value)``."""
        with self._lock:
            return list(self._commands)

    @property
    def frames(self) -> list[bytes]:
        """Every good frame addressed to this head."""
        with self._lock:
            return list(self._frames)

    @property
    def pan_cw(self) -> float:
        """Pan, degrees clockwise seen from above, in [0, 360)."""
        with self._lock:
            return self._pan % 360.0

    @property
    def tilt_down(self) -> float:
        """Tilt, degrees, positive down."""
        with self._lock:
            return self._tilt

    def set_position(self, pan_cw: float, tilt_down: float) -> None:
        """Put the head there at once (for start-up states in tests)."""
        with self._lock:
            self._pan = self._pan_target = pan_cw % 360.0
            self._tilt = self._tilt_target = tilt_down

    def inject(self, data: bytes) -> None:
        """Write raw bytes now (pty, and the last UDP peer)."""
        self._write_pty(data)
        if self._udp is not None and self._peer is not None:
            with contextlib.suppress(OSError):
                self._udp.sendto(data, self._peer)

    # ------------------------------------------------------------------ wire values

    def tilt_to_wire(self, tilt_down: float) -> int:
        v = round(tilt_down * 100.0)
        return (v if self.tilt_encoding == "down_positive" else -v) % 36000

    def wire_to_tilt(self, value: int) -> float:
        signed = value - 36000 if value > 18000 else value
        return (signed if self.tilt_encoding == "down_positive" else -signed) / 100.0

    # ------------------------------------------------------------------ the thread

    def _serve(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            fds = [self._wake_r, self._master]
            if self._udp is not None:
                fds.append(self._udp.fileno())
            try:
                ready, _, _ = select.select(fds, [], [], 0.01)
            except (OSError, ValueError):
                break
            now = time.monotonic()
            self._move(now - last)
            last = now
            if self._stop.is_set():
                break
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
                if data:
                    self._inbuf += data
                    for frame in self._frames_in(self._inbuf):
                        self._obey(frame, self._write_pty)
            if self._udp is not None and self._udp.fileno() in ready:
                try:
                    data, peer = self._udp.recvfrom(2048)
                except OSError:
                    continue
                self._peer = peer
                udp = self._udp

                def reply(
                    out: bytes, udp: socket.socket = udp, peer: tuple[str, int] = peer
                ) -> None:
                    with contextlib.suppress(OSError):
                        udp.sendto(out, peer)

                buf = bytearray(data)
                for frame in self._frames_in(buf):
                    self._obey(frame, reply)

    def _frames_in(self, buf: bytearray) -> list[bytes]:
        """Complete good frames from ``buf`` (consumed); bad bytes are dropped."""
        out = []
        while True:
            i = buf.find(0xFF)
            if i < 0:
                buf.clear()
                break
            del buf[:i]
            if len(buf) < 7:
                break
            if _sum(buf[1:6]) == buf[6]:
                out.append(bytes(buf[:7]))
                del buf[:7]
            else:
                del buf[:1]
        return out

    def _write_pty(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            os.write(self._master, data)

    def _move(self, dt: float) -> None:
        with self._lock:
            err = (self._pan_target - self._pan + 180.0) % 360.0 - 180.0  # shortest way
            step = self.pan_speed * dt
            self._pan = (self._pan + min(max(err, -step), step)) % 360.0
            step = self.tilt_speed * dt
            self._tilt += min(max(self._tilt_target - self._tilt, -step), step)

    def _obey(self, frame: bytes, reply: Callable[[bytes], None]) -> None:
        addr, cmd1, cmd2, d1, d2 = frame[1:6]
        if addr != self.address:
            return
        with self._lock:
            self._frames.append(frame)
        value = d1 * 256 + d2
        out: bytes | None = None
        if cmd1 == 0 and cmd2 in (0x4B, 0x4D):
            if value < 36000:
                with self._lock:
                    if cmd2 == 0x4B:
                        self._commands.append(("pan", value))
                        self._pan_target = value / 100.0
                    else:
                        self._commands.append(("tilt", value))
                        lo, hi = self.tilt_limits
                        self._tilt_target = min(max(self.wire_to_tilt(value), lo), hi)
            out = self._ack()
        elif cmd1 == 0 and cmd2 == 0x51:
            out = self._answer(0x59, round(self.pan_cw * 100.0) % 36000)
        elif cmd1 == 0 and cmd2 == 0x53:
            out = self._answer(0x5B, self.tilt_to_wire(self.tilt_down))
        elif cmd1 == 0 and cmd2 == 0 and d1 == 0 and d2 == 0:  # stop
            with self._lock:
                self._pan_target, self._tilt_target = self._pan, self._tilt
            out = self._ack()
        else:
            out = self._ack()
        if out is None or self.mute:
            return
        if self.garble > 0:
            self.garble -= 1
            out = GARBAGE
        reply(out)

    def _ack(self) -> bytes | None:
        if not self.ack:
            return None
        return bytes((0xFF, self.address, 0x00, self.address & 0xFF))

    def _answer(self, cmd2: int, value: int) -> bytes:
        body = bytes((self.address, 0x00, cmd2, value >> 8, value & 0xFF))
        ck = _sum(body)
        if self.bad_checksum > 0:
            self.bad_checksum -= 1
            ck = (ck + 1) % 256
        return b"\xff" + body + bytes((ck,))


def main(argv: Sequence[str] | None = None) -> None:
    """Serve one emulated head until interrupted, printing where it listens."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--udp-port", type=int, default=None, help="UDP port on 127.0.0.1 (0: any)")
    ap.add_argument("--address", type=int, default=1, help="Pelco-D address (1..255)")
    ap.add_argument("--tilt-encoding", choices=ENCODINGS, default="down_positive")
    ap.add_argument("--ack", action="store_true", help="send 4-byte general replies")
    args = ap.parse_args(argv)
    emu = PelcoDEmulator(
        address=args.address,
        udp_port=args.udp_port,
        tilt_encoding=args.tilt_encoding,
        ack=args.ack,
    )
    with emu:
        where = f"serial {emu.pty_path}"
        if args.udp_port is not None:
            where += f" and {emu.udp_link}"
        print(f"Pelco-D emulator (address {emu.address}) on {where}", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while True:
                time.sleep(1.0)


if __name__ == "__main__":
    main()
