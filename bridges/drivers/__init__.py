"""Vehicle drivers for :class:`damn.bridge.VehicleBridge`.

- :mod:`bridges.drivers.sim` — the simulator's hardware interface over the bus
  (``hw/<device>/cmd`` and ``hw/<device>/state``), plus ``FakeHardware``.
- :mod:`bridges.drivers.mavlink` — ArduPilot Rover (GUIDED) or PX4 (OFFBOARD) over
  MAVLink (pymavlink); moving setpoints only while engaged, guided and armed.
- :mod:`bridges.drivers.ros2` — ``geometry_msgs/Twist`` or ``TwistStamped``: CDR on a
  Zenoh key (zenoh-bridge-ros2dds convention), ROS 2 over rmw_zenoh, or rclpy;
  optional ``nav_msgs/Odometry`` back.
- :mod:`bridges.drivers.rmw_zenoh` — rmw_zenoh's keys, RIHS01 type hashes,
  attachment and liveliness tokens (used by ``ros2`` with ``via="rmw_zenoh"``).

Driver modules import their third-party libraries lazily (in ``open``), so
listing them never requires pymavlink, rosbags, rclpy or xxhash.
"""
