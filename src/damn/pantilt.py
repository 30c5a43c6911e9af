"""The pan-tilt bridge base (layer 5): head commands in, device commands out, safely.

A :class:`PanTiltBridge` is the one process allowed to move a camera head. It
follows ``cmd/<command>`` (:class:`~damn.messages.PanTiltCommand`, from the
field-of-regard arbiter) and ``estop`` under the rules of the shared
:class:`~damn.gate.SafetyGate` (watchdog, e-stop latch, limits, on-arrival
sends), hands exactly one :class:`~damn.messages.PanTiltCommand` per send to a
:class:`HeadDriver`
(the simulator's head, a FLIR PTU, a Pelco-D or VISCA head, a MAVLink gimbal),
and republishes what the driver measures as :class:`~damn.messages.HeadState`
on ``state/<head>``. Angles are radians in the vehicle frame: pan about z,
positive left; tilt positive down (``docs/protocol.md``, PanTiltCommand).

For a head the gate's rules mean:

- **Limits.** Pan and tilt are clipped to ``[pan_min, pan_max]`` and
  ``[tilt_min, tilt_max]``; per send they move toward the target by at most
  ``pan_rate_max * dt`` and ``tilt_rate_max * dt`` (``None``: no rate limit).
- **Command loss** (the watchdog: no fresh command for ``deadline_s``) and
  **e-stop**: ``on_loss = "hold"`` (default) keeps the head where it was last
  commanded; ``"park"`` sends it to ``(park_pan, park_tilt)``. Safe commands
  are not ramped (the device moves at its own speed), and driving resumes
  only on a command that arrives after an e-stop release.
- **Malformed input never moves the head**: non-finite commands are refused
  and counted (``rejected``); a driver that gets garbage or no answer from its
  device counts it in its own info (``driver.*``) and reports it in
  ``HeadState.fault``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import msgspec

from damn.gate import GatedBridge, finite
from damn.geometry import toward
from damn.messages import HeadState, PanTiltCommand

OnLoss = Literal["hold", "park"]


@runtime_checkable
class HeadDriver(Protocol):
    """What a pan-tilt bridge needs from a device driver.

    ``__init__`` is pure configuration (no I/O). ``open(bridge)`` runs once in
    the bridge's ``setup`` and must not block the event loop (it may await the
    device's start-up, bounded by its own timeout, and raise ``ConnectionError``
    with a one-line reason when the device does not answer). ``send(command,
    now_ns)`` is called once per send of the gate with the
    :class:`~damn.messages.PanTiltCommand` to point at (``pan``, ``tilt``: rad,
    vehicle frame, already limited; the arbiter's, or the park position from the
    bridge itself, see :meth:`PanTiltBridge.safe_command`) and never blocks:
    it queues the newest target for the driver's own writer task. ``poll_state()`` returns the newest measured
    :class:`~damn.messages.HeadState` not returned before, or None. ``close()``
    stops the writer, leaves the head holding where the protocol allows, and is
    safe after a failed or missing ``open``. An optional ``info()`` returns
    counters (``replies``, ``malformed``, ``timeouts``, ``errors``, ...) for the
    bridge's status.
    """

    async def open(self, bridge: Any) -> None: ...

    def send(self, command: PanTiltCommand, now_ns: int) -> None: ...

    def poll_state(self) -> HeadState | None: ...

    async def close(self) -> None: ...


def _check_rate(name: str, value: float | None) -> None:
    if value is not None and not (finite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 (or None: no limit), got {value!r}")


@dataclass(frozen=True, slots=True)
class HeadLimits:
    """A head's envelope (rad) and rate limits (rad/s; ``None``: no limit)."""

    pan_min: float = -math.pi
    pan_max: float = math.pi
    tilt_min: float = -math.radians(30.0)
    tilt_max: float = math.radians(90.0)
    pan_rate_max: float | None = math.radians(90.0)
    tilt_rate_max: float | None = math.radians(60.0)

    def __post_init__(self) -> None:
        for name in ("pan_min", "pan_max", "tilt_min", "tilt_max"):
            if not finite(getattr(self, name)):
                raise ValueError(
                    f"{name} must be a finite angle (rad), got {getattr(self, name)!r}"
                )
        if not self.pan_min <= self.pan_max:
            raise ValueError(f"pan_min {self.pan_min} must be <= pan_max {self.pan_max}")
        if not self.tilt_min <= self.tilt_max:
            raise ValueError(f"tilt_min {self.tilt_min} must be <= tilt_max {self.tilt_max}")
        _check_rate("pan_rate_max", self.pan_rate_max)
        _check_rate("tilt_rate_max", self.tilt_rate_max)

    def clip(self, pan: float, tilt: float) -> tuple[float, float]:
        """Clip to the envelope."""
        p = min(max(pan, self.pan_min), self.pan_max)
        t = min(max(tilt, self.tilt_min), self.tilt_max)
        return p + 0.0, t + 0.0

    def step(
        self, prev: tuple[float, float], target: tuple[float, float], dt: float
    ) -> tuple[float, float]:
        """Move from ``prev`` toward ``target`` (both ``(pan, tilt)``) in ``dt`` s."""
        return (
            toward(
                prev[0], target[0], None if self.pan_rate_max is None else self.pan_rate_max * dt
            ),
            toward(
                prev[1], target[1], None if self.tilt_rate_max is None else self.tilt_rate_max * dt
            ),
        )


class PanTiltBridge(GatedBridge[PanTiltCommand, HeadState, HeadDriver]):
    """Turns ``cmd/<command>`` into device commands, with watchdog, e-stop and limits.

    Parameters (all keyword): ``driver`` (registered name, ``module:Class`` or a
    :class:`HeadDriver`), ``rate_hz`` (20), ``deadline_s`` (watchdog, 1.0),
    ``head`` (the state topic name, ``"head"``), ``command`` (the arbiter's
    name, ``"regard"``), the :class:`HeadLimits` fields in radians,
    ``on_loss`` (``"hold"`` or ``"park"``), ``park_pan`` / ``park_tilt`` (rad,
    0 and 0.3), ``start_estopped``, ``on_arrival``; every other keyword goes to
    the driver.
    """

    command_kind: ClassVar[str] = "head"
    state_kind: ClassVar[str] = "head"

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        driver: str | HeadDriver = "sim",
        rate_hz: float = 20.0,
        deadline_s: float = 1.0,
        head: str = "head",
        command: str = "regard",
        pan_min: float = -math.pi,
        pan_max: float = math.pi,
        tilt_min: float = -math.radians(30.0),
        tilt_max: float = math.radians(90.0),
        pan_rate_max: float | None = math.radians(90.0),
        tilt_rate_max: float | None = math.radians(60.0),
        on_loss: OnLoss = "hold",
        park_pan: float = 0.0,
        park_tilt: float = 0.3,
        start_estopped: bool = False,
        on_arrival: bool = False,
        **driver_params: Any,
    ) -> None:
        super().__init__(
            name,
            ns=ns,
            command_type=PanTiltCommand,
            state_type=HeadState,
            command=command,
            state_name=head,
            rate_hz=rate_hz,
            deadline_s=deadline_s,
            start_estopped=start_estopped,
            on_arrival=on_arrival,
        )
        if on_loss not in ("hold", "park"):
            raise ValueError(f"on_loss must be 'hold' or 'park', got {on_loss!r}")
        self.head = head
        self.on_loss: OnLoss = on_loss
        self.limits = HeadLimits(
            pan_min=pan_min,
            pan_max=pan_max,
            tilt_min=tilt_min,
            tilt_max=tilt_max,
            pan_rate_max=pan_rate_max,
            tilt_rate_max=tilt_rate_max,
        )
        if not finite(park_pan, park_tilt):
            raise ValueError(f"park position must be finite, got ({park_pan!r}, {park_tilt!r})")
        pp, pt = self.limits.clip(park_pan, park_tilt)
        self._park = PanTiltCommand(source=self.name, seq=0, stamp_ns=0, pan=pp, tilt=pt)
        self.driver_name, self.driver = self.make_driver(driver, driver_params)

    # ------------------------------------------------------------------ the gate's policy

    def check_command(self, cmd: PanTiltCommand) -> bool:
        return finite(cmd.pan, cmd.tilt)

    def safe_command(self, last: PanTiltCommand | None) -> PanTiltCommand:
        """``hold``: the last command sent, as it is (the park position before any);
        ``park``: the park position, a command message from this bridge (``source`` its
        name, ``seq`` 0, ``stamp_ns`` 0: it answers no arbiter command)."""
        if self.on_loss == "hold" and last is not None:
            return last
        return self._park

    def is_stop(self, cmd: PanTiltCommand) -> bool:
        return self.gate.state.mode != "driving"

    def seed_command(self, state: HeadState | None) -> PanTiltCommand | None:
        """Taking over from another bridge: the rate limits start from the measured angles."""
        if state is None:
            return None
        p, t = self.limits.clip(state.pan, state.tilt)
        return msgspec.structs.replace(self._park, pan=p, tilt=t)

    def limit_command(
        self, prev: PanTiltCommand, target: PanTiltCommand, dt: float
    ) -> PanTiltCommand:
        p, t = self.limits.step(
            (prev.pan, prev.tilt), self.limits.clip(target.pan, target.tilt), dt
        )
        return msgspec.structs.replace(target, pan=p, tilt=t)

    def command_source(self, cmd: PanTiltCommand) -> str:
        return cmd.source

    def command_info(self, cmd: PanTiltCommand) -> dict[str, str]:
        return {"pan": f"{cmd.pan:.6g}", "tilt": f"{cmd.tilt:.6g}"}

    def send_command(self, cmd: PanTiltCommand, now_ns: int) -> None:
        self.driver.send(cmd, now_ns)

    def describe_limits(self) -> object:
        return f"{self.limits}, on loss {self.on_loss}"
