"""A FLIR (Directed Perception) PTU emulator: the ASCII command set on a pty and on TCP.

It follows the PTU command reference as summarised in ``/work/shared/design/wave2.md``
C.1, independently of :mod:`bridges.drivers.flir_ptu`:

- commands end with a space, CR or LF; names are case-insensitive;
- ``*`` (+ result) CR LF on success, ``!`` + message CR LF on failure; verbose
  replies until ``FT`` (terse), echo on until ``ED`` (an echoing device prints
  the command before its reply: ``ED * Echoing OFF``);
- ``PP``/``TP`` (query or set the absolute position in counts, refused beyond
  the limits with ``! Maximum allowable Pan position is 3090``), ``PS``/``TS``
  (speed, counts/s), ``PR``/``TR`` (resolution, arc-seconds per count),
  ``PN``/``PX``/``TN``/``TX`` (limits), ``FT``/``FV``, ``ED``/``EE``, ``H``
  (halt); anything else gets ``! Illegal command``.

The head moves toward its targets at its speeds (counts/s), integrated in the
emulator's thread. Positive pan is to the left and positive tilt is up (an
upright PTU). One thread serves a pty (``pty_path``: open it as a serial
port) and, when ``tcp_port`` is not None, TCP on 127.0.0.1 (``tcp_link``).

Fault knobs (plain attributes, settable while it runs): ``banner`` (lines sent
before the first reply on the pty, and on each TCP connection), ``mute``
(ignore all input), ``garble`` (the next N replies are replaced by garbage
bytes), ``error`` (a message: every position command is refused with ``!
<error>``), and :meth:`inject` (write raw bytes now). Records: ``commands``
(every position command received, e.g. ``"PP1234"``, accepted or not) and
``received`` (every command).

Standalone: ``python -m bridges.emulators.flir_ptu --tcp-port 4000``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import select
import socket
import threading
import time
from collections.abc import Sequence

from bridges.emulators.base import Emulator

GARBAGE = b"\x8f\xfe#%\x00&\xa0 ~\r\n"
"""What a garbled reply is replaced by."""
_TOKEN = re.compile(r"([A-Z@]+)(.*)")


class _Conn:
    """One byte stream the emulator answers on (the pty master or a TCP client)."""

    def __init__(self, fd: int, sock: socket.socket | None = None) -> None:
        self.fd = fd
        self.sock = sock
        self.inbuf = bytearray()
        self.replied = False

    def write(self, data: bytes) -> None:
        try:
            if self.sock is not None:
                self.sock.sendall(data)
            else:
                os.write(self.fd, data)
        except (BlockingIOError, OSError):
            pass  # nobody reading: a real device's output is lost too


class FlirPtuEmulator(Emulator):
    """One emulated PTU on a pty and (optionally) TCP 127.0.0.1.

    ``tcp_port``: None (no TCP), 0 (a free port) or a port number. Resolutions
    in arc-seconds per count, limits and speeds in counts (and counts/s).
    Start with :meth:`start` (or ``with``), stop with :meth:`stop`.
    """

    def __init__(
        self,
        *,
        tcp_port: int | None = None,
        pan_resolution: float = 92.5714,
        tilt_resolution: float = 46.2857,
        pan_limits: tuple[int, int] = (-3090, 3090),
        tilt_limits: tuple[int, int] = (-907, 604),
        pan_speed: float = 2000.0,
        tilt_speed: float = 2000.0,
        echo: bool = True,
        terse: bool = False,
        banner: Sequence[str] = (),
    ) -> None:
        self.pan_resolution = pan_resolution
        self.tilt_resolution = tilt_resolution
        self.pan_limits = pan_limits
        self.tilt_limits = tilt_limits
        self.pan_speed = pan_speed
        self.tilt_speed = tilt_speed
        self.echo = echo
        self.terse = terse
        # fault knobs
        self.banner: list[str] = list(banner)
        self.mute = False
        self.garble = 0
        self.error: str | None = None
        # head (counts, floats while moving)
        self._lock = threading.Lock()
        self._pan = 0.0
        self._tilt = 0.0
        self._pan_target = 0.0
        self._tilt_target = 0.0
        self._commands: list[str] = []
        self._received: list[str] = []
        self._requested_tcp = tcp_port
        super().__init__()
        self._listener: socket.socket | None = None
        self._conns: list[_Conn] = []

    # ------------------------------------------------------------------ life cycle

    thread_name = "flir-ptu-emulator"

    def _open(self) -> None:
        """Open the pty (and the TCP listener)."""
        self._open_pty()
        self._conns.append(_Conn(self._master))
        if self._requested_tcp is not None:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind(("127.0.0.1", self._requested_tcp))
            ls.listen(4)
            ls.setblocking(False)
            self._listener = ls

    def _close(self) -> None:
        """Close the pty and the sockets."""
        for c in self._conns:
            if c.sock is not None:
                c.sock.close()
        self._conns.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        self._close_pty()

    # ------------------------------------------------------------------ for tests

    @property
    def tcp_port(self) -> int:
        """The TCP port listened on (after :meth:`start`)."""
        if self._listener is None:
            raise RuntimeError("no TCP listener (tcp_port=None, or not started)")
        return int(self._listener.getsockname()[1])

    @property
    def tcp_link(self) -> str:
        """``tcp:127.0.0.1:<port>``, the driver's link string."""
        return f"tcp:127.0.0.1:{self.tcp_port}"

    @property
    def commands(self) -> list[str]:
        """Every position command received (``PP<n>``/``TP<n>``), accepted or not."""
        with self._lock:
            return list(self._commands)

    @property
    def received(self) -> list[str]:
        """Every command received, as written (upper case)."""
        with self._lock:
            return list(self._received)

    @property
    def position(self) -> tuple[int, int]:
        """The head's (pan, tilt) in counts (positive: left, up)."""
        with self._lock:
            return round(self._pan), round(self._tilt)

    @property
    def target(self) -> tuple[int, int]:
        """The (pan, tilt) targets in counts."""
        with self._lock:
            return round(self._pan_target), round(self._tilt_target)

    def inject(self, data: bytes) -> None:
        """Write raw bytes to every connection now (unsolicited output)."""
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            c.write(data)

    # ------------------------------------------------------------------ the thread

    def _serve(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            fds: list[int] = [self._wake_r, *(c.fd for c in self._conns)]
            if self._listener is not None:
                fds.append(self._listener.fileno())
            try:
                ready, _, _ = select.select(fds, [], [], 0.01)
            except (OSError, ValueError):
                break
            now = time.monotonic()
            self._move(now - last)
            last = now
            if self._stop.is_set():
                break
            for fd in ready:
                if fd == self._wake_r:
                    continue
                if self._listener is not None and fd == self._listener.fileno():
                    self._accept()
                    continue
                conn = next((c for c in self._conns if c.fd == fd), None)
                if conn is not None:
                    self._read(conn)

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        sock.setblocking(True)
        sock.settimeout(1.0)
        conn = _Conn(sock.fileno(), sock)
        with self._lock:
            self._conns.append(conn)
        for line in self.banner:
            conn.write(line.encode("ascii", "replace") + b"\r\n")
        conn.replied = True  # the banner went out on connect

    def _read(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(4096) if conn.sock is not None else os.read(conn.fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            if conn.sock is not None:  # the client went away
                with self._lock:
                    self._conns.remove(conn)
                conn.sock.close()
            return
        if self.mute:
            return
        conn.inbuf += data
        while True:
            ends = [i for i in (conn.inbuf.find(d) for d in (b" ", b"\r", b"\n")) if i >= 0]
            if not ends:
                if len(conn.inbuf) > 256:
                    conn.inbuf.clear()  # a line noise flood: drop it
                break
            i = min(ends)
            token = bytes(conn.inbuf[:i]).decode("ascii", "replace").strip().upper()
            del conn.inbuf[: i + 1]
            if token:
                self._answer(conn, token)

    def _answer(self, conn: _Conn, token: str) -> None:
        if not conn.replied:
            conn.replied = True
            for line in self.banner:
                conn.write(line.encode("ascii", "replace") + b"\r\n")
        echo = self.echo
        reply = self.execute(token)
        if self.garble > 0:
            self.garble -= 1
            conn.write(GARBAGE)
            return
        conn.write(((token + " ") if echo else "").encode("ascii", "replace") + reply + b"\r\n")

    def _move(self, dt: float) -> None:
        with self._lock:
            self._pan = _toward(self._pan, self._pan_target, self.pan_speed * dt)
            self._tilt = _toward(self._tilt, self._tilt_target, self.tilt_speed * dt)

    # ------------------------------------------------------------------ the command set

    def execute(self, token: str) -> bytes:
        """The reply (without CR LF) to one command, updating the head."""
        with self._lock:
            self._received.append(token)
        m = _TOKEN.fullmatch(token)
        if m is None:
            return b"! Illegal command"
        name, arg = m.group(1), m.group(2)
        if name in ("PP", "TP") and arg:
            with self._lock:
                self._commands.append(token)
        v = self._int(arg)
        if arg and v is None:
            return b"! Illegal argument"
        text = self._command(name, v)
        return text.encode("ascii")

    @staticmethod
    def _int(arg: str) -> int | None:
        try:
            return int(arg) if arg else None
        except ValueError:
            return None

    def _result(self, verbose: str, value: float | int) -> str:
        return f"* {value}" if self.terse else f"* {verbose} {value}"

    def _command(self, name: str, v: int | None) -> str:
        axes = {"P": ("Pan", self.pan_limits), "T": ("Tilt", self.tilt_limits)}
        if name in ("PP", "TP"):
            axis, (lo, hi) = axes[name[0]]
            if v is None:
                pos = self.position[0 if name == "PP" else 1]
                return self._result(f"Current {axis} position is", pos)
            if self.error is not None:
                return f"! {self.error}"
            if v > hi:
                return f"! Maximum allowable {axis} position is {hi}"
            if v < lo:
                return f"! Minimum allowable {axis} position is {lo}"
            with self._lock:
                if name == "PP":
                    self._pan_target = float(v)
                else:
                    self._tilt_target = float(v)
            return "*"
        if name in ("PS", "TS"):
            axis = axes[name[0]][0]
            if v is None:
                speed = self.pan_speed if name == "PS" else self.tilt_speed
                return self._result(f"Target {axis} speed is", round(speed))
            if v <= 0:
                return f"! Illegal {axis} speed {v}"
            if name == "PS":
                self.pan_speed = float(v)
            else:
                self.tilt_speed = float(v)
            return "*"
        if v is not None:
            return "! Illegal argument"
        if name in ("PR", "TR"):
            res = self.pan_resolution if name == "PR" else self.tilt_resolution
            return f"* {res:g}" if self.terse else f"* {res:f} seconds arc per position"
        if name in ("PN", "PX", "TN", "TX"):
            axis, (lo, hi) = axes[name[0]]
            which = "Minimum" if name[1] == "N" else "Maximum"
            return self._result(f"{which} {axis} position is", lo if name[1] == "N" else hi)
        if name == "FT":
            self.terse = True
            return "*"
        if name == "FV":
            self.terse = False
            return "* Verbose mode"
        if name == "ED":
            self.echo = False
            return "*" if self.terse else "* Echoing OFF"
        if name == "EE":
            self.echo = True
            return "*" if self.terse else "* Echoing ON"
        if name == "H":
            with self._lock:
                self._pan_target, self._tilt_target = self._pan, self._tilt
            return "*"
        return "! Illegal command"


def _toward(cur: float, target: float, step: float) -> float:
    return cur + min(max(target - cur, -step), step)


def main(argv: Sequence[str] | None = None) -> None:
    """Serve one emulated PTU until interrupted, printing where it listens."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--tcp-port", type=int, default=4000, help="TCP port on 127.0.0.1 (0: any)")
    ap.add_argument("--banner", action="store_true", help="send a power-up banner first")
    args = ap.parse_args(argv)
    banner = ["Pan-Tilt Controller v3.0.4, (C)1993-2006 FLIR"] if args.banner else []
    with FlirPtuEmulator(tcp_port=args.tcp_port, banner=banner) as emu:
        print(f"FLIR PTU emulator on {emu.tcp_link} and serial {emu.pty_path}", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while True:
                time.sleep(1.0)


if __name__ == "__main__":
    main()
