"""The pan-tilt bridge program: :class:`damn.pantilt.PanTiltBridge` with the stock drivers.

Run it as ``damn run bridges.pantilt:PanTiltBridge --name head_bridge --params
'{"driver": "sim"}'``. Drivers (every other parameter goes to the driver):

- ``sim`` (:class:`bridges.drivers.head_sim.SimHeadDriver`): the simulator's
  head on ``hw/<device>/cmd`` and ``hw/<device>/state``; ``device`` (``"head"``).
- ``flir-ptu`` (:mod:`bridges.drivers.flir_ptu`): FLIR / Directed Perception
  PTU ASCII protocol over serial or TCP (port 4000).
- ``pelco-d`` (:mod:`bridges.drivers.pelco_d`): Pelco-D frames over serial
  (RS-485) or UDP.
- ``visca`` (:mod:`bridges.drivers.visca`): Sony VISCA over serial or IP (UDP 52381).
- ``mavlink-gimbal`` (:mod:`bridges.drivers.mavlink_gimbal`): MAVLink Gimbal
  Protocol v2, as a gimbal-manager client (the ``mavlink`` extra).

A ``module:Class`` entry names any other driver. Device emulators for each
protocol are in :mod:`bridges.emulators`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from damn.pantilt import HeadDriver, HeadLimits
from damn.pantilt import PanTiltBridge as _BridgeBase

DRIVERS: dict[str, str] = {
    "sim": "bridges.drivers.head_sim:SimHeadDriver",
    "flir-ptu": "bridges.drivers.flir_ptu:FlirPtuDriver",
    "pelco-d": "bridges.drivers.pelco_d:PelcoDDriver",
    "visca": "bridges.drivers.visca:ViscaDriver",
    "mavlink-gimbal": "bridges.drivers.mavlink_gimbal:MavlinkGimbalDriver",
}


class PanTiltBridge(_BridgeBase):
    """The pan-tilt bridge with the stock head drivers registered."""

    drivers: ClassVar[Mapping[str, str]] = DRIVERS


__all__ = ["DRIVERS", "HeadDriver", "HeadLimits", "PanTiltBridge"]
