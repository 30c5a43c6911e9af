"""The vehicle bridge program: :class:`damn.bridge.VehicleBridge` with the stock drivers.

Run it as ``damn run bridges.vehicle:VehicleBridge --name bridge --params
'{"driver": "sim"}'``. Drivers (every other parameter goes to the driver):

- ``sim`` (:class:`bridges.drivers.sim.SimDriver`): ``device`` (``"vehicle"``);
  the simulator's ``hw/<device>/cmd`` and ``hw/<device>/state``.
- ``mavlink`` (:class:`bridges.drivers.mavlink.MavlinkDriver`): ArduPilot
  Rover (GUIDED) or PX4 (``autopilot="px4"``, OFFBOARD); ``connection``
  (``"udpout:127.0.0.1:14550"``), ``arm``, ``reengage``, ``source_system``
  (255), ... (see the module).
- ``ros2`` (:class:`bridges.drivers.ros2.Ros2Driver`): ``geometry_msgs/Twist``
  or ``TwistStamped`` (``message``), ``via="zenoh"`` as CDR on Zenoh key ``key``
  (``"cmd_vel"``, optional ``odom_key``), ``via="rmw_zenoh"`` as ROS 2's rmw_zenoh
  does (no bridge), or ``via="rclpy"`` through real ROS 2 (needs the
  ``ros2-rclpy`` extra); both on ``topic`` (``"cmd_vel"``) in ``domain_id``, with
  optional ``odom_topic``.

A ``module:Class`` entry names any other driver. What a driver implements, and
its optional hooks (``check_bridge``, ``info``), is :class:`damn.bridge.Driver`;
it sees the bridge as a :class:`damn.bridge.VehicleDriverContext`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from damn.bridge import BridgeState, Driver, Limits, VehicleDriverContext
from damn.bridge import VehicleBridge as _BridgeBase

DRIVERS: dict[str, str] = {
    "sim": "bridges.drivers.sim:SimDriver",
    "mavlink": "bridges.drivers.mavlink:MavlinkDriver",
    "ros2": "bridges.drivers.ros2:Ros2Driver",
}


class VehicleBridge(_BridgeBase):
    """The vehicle bridge with the ``sim``, ``mavlink`` and ``ros2`` drivers registered."""

    drivers: ClassVar[Mapping[str, str]] = DRIVERS


VehicleBridgeNode = VehicleBridge

__all__ = [
    "DRIVERS",
    "BridgeState",
    "Driver",
    "Limits",
    "VehicleBridge",
    "VehicleBridgeNode",
    "VehicleDriverContext",
]
