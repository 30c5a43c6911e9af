"""What the device emulators share: a serving thread, its start and stop, a context manager.

A subclass opens its transports in :meth:`Emulator._open` (a pty with
:meth:`Emulator._open_pty`, a UDP socket with :meth:`Emulator._open_udp`, a TCP
listener), serves them in :meth:`Emulator._serve` on a daemon
thread until :attr:`Emulator._stop` is set, and closes them in
:meth:`Emulator._close`. :meth:`Emulator.stop` also writes to a wake-up pipe
(``_wake_r`` is readable then), so a thread blocked in ``select`` returns at once.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import tty
from typing import ClassVar, Self


class Emulator:
    """The life cycle of an emulator: ``start()`` / ``stop()``, or ``with Emulator():``."""

    thread_name: ClassVar[str] = "emulator"

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r = -1
        self._wake_w = -1
        self._master = -1  # the pty an emulator serves (:meth:`_open_pty`), or -1
        self._slave = -1
        self._sock: socket.socket | None = None  # its UDP socket (:meth:`_open_udp`)

    def _open_pty(self) -> None:
        """Open a raw pty pair, the master non-blocking: the emulator serves the master,
        the driver opens :attr:`pty_path` as its serial port."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    @property
    def pty_path(self) -> str:
        """The serial device to open (the pty's slave side)."""
        return os.ttyname(self._slave)

    def _open_udp(self, host: str, port: int) -> None:
        """Bind the UDP socket the emulator serves (``port`` 0: a free one, :attr:`port`)."""
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))

    def _close_udp(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def port(self) -> int:
        """The UDP port it listens on."""
        if self._sock is None:
            raise RuntimeError("not a started UDP emulator")
        return int(self._sock.getsockname()[1])

    def _open(self) -> None:
        """Open the transports (the subclass's)."""

    def _close(self) -> None:
        """Close the transports (the subclass's); the serving thread has stopped."""

    def _serve(self) -> None:
        """Serve until ``self._stop`` is set (the subclass's, on the emulator's thread)."""
        raise NotImplementedError

    def start(self) -> Self:
        """Open the transports and start serving."""
        self._open()
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving; close the transports, the wake-up pipe and the thread."""
        self._stop.set()
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self._close()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
