"""Range readings of a real robot -> :class:`damn.messages.RangeScan` (pure, numpy only).

Three sources, each converted into damn's vehicle frame (x forward, y left, angles
counter-clockwise from +x, rad; ranges m):

- ROS 2 ``sensor_msgs/LaserScan`` (:func:`laserscan_to_rangescan`), read by REP 117;
- MAVLink ``DISTANCE_SENSOR`` (#132), one reading per rangefinder
  (:func:`distance_sensors_to_rangescan`);
- MAVLink ``OBSTACLE_DISTANCE`` (#330), 72 sectors (:func:`obstacle_distance_to_rangescan`).

MAVLink angles are in body FRD (x forward, y right, z down): a positive yaw is
*clockwise* seen from above, so every MAVLink angle changes sign here (FRD yaw 90 deg,
"right", is -pi/2 in damn's frame).

What a RangeScan can and cannot say: a beam holds a finite range; ``max_range`` means
"no return", and every consumer (``RangeScan.points``, the behaviors) reads a beam at
``max_range`` as *no obstacle point there*. It has no separate "unknown" value. So an
invalid reading (NaN, out of the sensor's range, ``UINT16_MAX``) is dropped -- it puts
no obstacle point, exactly as a beam that saw nothing -- and is counted in
:attr:`Converted.dropped`; a reading that would only be made of such beams (or, for a
LaserScan, has more than ``max_invalid_fraction`` of them) is :class:`Refused`, so no
scan is published and the behaviors reading it fall silent when their votes expire,
instead of voting on a blind sensor as if the world were empty.

Output beams always run counter-clockwise (``angle_increment > 0``), ``angle_min`` in
``[-pi, pi)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from damn.messages import Pose2D, RangeScan, pack_f32

UINT16_MAX = 65535
"""OBSTACLE_DISTANCE: a sector with this value is unknown / not used."""
MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
NORTH_ALIGNED_FRAMES = (MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED)
"""OBSTACLE_DISTANCE frames whose sector 0 is north + ``angle_offset`` (the default)."""
SIGNAL_INVALID = 1
"""DISTANCE_SENSOR.signal_quality: 0 = unknown, 1 = invalid signal, 100 = perfect."""
YAW_ORIENTATIONS = 8
"""MAV_SENSOR_ORIENTATION 0..7: ROTATION_NONE, YAW_45, ..., YAW_315 (the horizontal ones)."""
DISTANCE_SENSOR_ANGLE_MIN = -3.0 * math.pi / 4.0
"""The DISTANCE_SENSOR scan: 8 beams from -135 deg (back-right) every 45 deg to 180 (back)."""


class Refused(ValueError):
    """A reading that cannot become a scan; ``reason`` is a short counter name
    (``length``, ``increment``, ``range``, ``frame``, ``heading``, ``invalid``, ``empty``)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Converted(NamedTuple):
    """A scan and how many of the readings were dropped from it, by reason (``nan``,
    ``out_of_range``, ``unknown``, ``orientation``, ``invalid_signal``, ``range``)."""

    scan: RangeScan
    dropped: dict[str, int]


class DistanceReading(Protocol):
    """The fields of a MAVLink DISTANCE_SENSOR used here (a pymavlink message has them):
    distances in cm, ``orientation`` a MAV_SENSOR_ORIENTATION."""

    @property
    def orientation(self) -> int: ...
    @property
    def min_distance(self) -> int: ...
    @property
    def max_distance(self) -> int: ...
    @property
    def current_distance(self) -> int: ...


def _wrap(a: float) -> float:
    """An angle (rad) in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _scan(
    stamp_ns: int, pose: Pose2D, angle_min: float, increment: float, max_range: float, r: ArrayLike
) -> RangeScan:
    """A RangeScan with counter-clockwise beams (a negative ``increment`` is reversed).

    Ranges travel as float32: ``max_range`` is rounded up to a float32 and every
    ``r >= max_range`` is set to it, so "no return" stays exactly ``max_range`` on the wire
    (a float32 just below it would read as a return)."""
    ranges = np.asarray(r, dtype=np.float64)
    top = np.float32(max_range)
    if float(top) < max_range:
        top = np.nextafter(top, np.float32(np.inf))
    ranges = np.where(ranges >= max_range, float(top), ranges)
    max_range = float(top)
    if increment < 0:
        angle_min += increment * (ranges.size - 1)
        increment = -increment
        ranges = ranges[::-1]
    return RangeScan(
        stamp_ns=stamp_ns,
        pose=pose,
        angle_min=_wrap(angle_min),
        angle_increment=increment,
        max_range=max_range,
        ranges=pack_f32(ranges),
    )


def _count(**counts: int) -> dict[str, int]:
    return {k: int(v) for k, v in counts.items() if v}


# --------------------------------------------------------------------------- LaserScan


def laserscan_to_rangescan(
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    ranges: ArrayLike,
    stamp_ns: int,
    pose: Pose2D,
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    max_invalid_fraction: float = 0.5,
) -> Converted:
    """A ``sensor_msgs/LaserScan`` (angles rad CCW in the scanner's frame, ranges m)
    as a RangeScan in the vehicle frame; ``mount`` is the scanner's pose on the vehicle
    (x, y m; yaw rad CCW), ``pose`` the vehicle's.

    Each beam, by REP 117 and the LaserScan definition:

    - ``range_min <= r < range_max``: an obstacle at ``r``;
    - ``r == range_max`` or ``+inf`` (no return within ``range_max``): no obstacle, the
      scan's ``max_range``;
    - ``-inf`` (closer than ``range_min``): an obstacle at ``range_min``;
    - ``NaN`` (invalid): dropped (``nan``); a finite value outside
      ``[range_min, range_max]`` is discarded as the message says (``out_of_range``).
      Dropped beams put no obstacle point; more than ``max_invalid_fraction`` of them
      and the scan is :class:`Refused` (``invalid``): a blinded scanner is not an
      empty world.

    Any beam count, angular span and sign of ``angle_increment``. A scanner at the
    vehicle's origin (only a yaw) converts exactly: the beams are turned by the yaw.
    Anywhere else, RangeScan's beams all start at the vehicle origin and cannot hold the
    scanner's rays: the obstacle points are moved into the vehicle frame and *re-binned*
    into a full circle of beams around the vehicle origin, ``ceil(2 pi / |angle_increment|)``
    of them, each holding the nearest point whose bearing rounds to it (a point is off its
    true bearing by at most half an increment); ``max_range`` becomes ``range_max`` plus
    the mount's distance from the origin, and beams without a point read no return.
    """
    r = np.asarray(ranges, dtype=np.float64).ravel()
    if r.size == 0:
        raise Refused("empty", "the scan has no beams")
    if not (math.isfinite(angle_min) and math.isfinite(angle_increment) and angle_increment):
        raise Refused("increment", f"angle_min {angle_min}, angle_increment {angle_increment}")
    if not (math.isfinite(range_min) and math.isfinite(range_max) and 0 <= range_min < range_max):
        raise Refused("range", f"range_min {range_min}, range_max {range_max} (m)")
    mx, my, myaw = (float(v) for v in mount)
    nan = np.isnan(r)
    finite = np.isfinite(r)
    outside = finite & ((r < range_min) | (r > range_max))
    invalid = int(nan.sum() + outside.sum())
    if invalid == r.size or invalid > max_invalid_fraction * r.size:
        raise Refused("invalid", f"{invalid} of {r.size} beams are NaN or out of range")
    hit = np.where(np.isneginf(r), range_min, r)  # too close: an obstacle at range_min
    hit = np.where(nan | outside | np.isposinf(r), range_max, hit)  # no point
    dropped = _count(nan=int(nan.sum()), out_of_range=int(outside.sum()))
    if mx == 0.0 and my == 0.0:
        return Converted(
            _scan(stamp_ns, pose, angle_min + myaw, angle_increment, range_max, hit), dropped
        )
    has_point = hit < range_max
    a = angle_min + myaw + angle_increment * np.flatnonzero(has_point)
    px = mx + hit[has_point] * np.cos(a)
    py = my + hit[has_point] * np.sin(a)
    n = math.ceil(2.0 * math.pi / abs(angle_increment) - 1e-9)
    step = 2.0 * math.pi / n
    max_range = range_max + math.hypot(mx, my)
    out = np.full(n, max_range)
    bins = np.rint((np.arctan2(py, px) + math.pi) / step).astype(np.int64) % n
    np.minimum.at(out, bins, np.hypot(px, py))
    return Converted(_scan(stamp_ns, pose, -math.pi, step, max_range, out), dropped)


# --------------------------------------------------------------------------- MAVLink


def distance_sensors_to_rangescan(
    readings: Iterable[DistanceReading], stamp_ns: int, pose: Pose2D
) -> Converted:
    """MAVLink ``DISTANCE_SENSOR`` readings (one per rangefinder; distances cm) as one
    8-beam scan: beam ``j`` at ``-135 + 45 j`` deg (vehicle frame, CCW), from -135
    (back-right) to 180 (back).

    ``orientation`` places a reading: MAV_SENSOR_ORIENTATION 0..7 are yaws of 0, 45, ...
    315 deg in body FRD, clockwise: 0 forward, 2 (YAW_90) right, 4 back, 6 (YAW_270)
    left, as ArduPilot's ``RNGFND_ORIENT`` and the rotation itself say (the XML's field
    comment calls YAW_90 left-facing; the enum is a rotation about FRD's down axis, which
    turns forward to the right). So FRD yaw ``45 k`` deg is ``-45 k`` deg here. Any other
    orientation (up, down, pitched, custom) is dropped (``orientation``).

    A reading: ``current_distance >= max_distance`` is no obstacle (no return);
    ``current_distance < min_distance`` is an obstacle at ``min_distance`` (too close to
    measure, as REP 117 reads ``-inf``); in between, an obstacle at it. Dropped:
    ``signal_quality == 1`` (invalid signal, when the field is there: ``invalid_signal``),
    ``max_distance <= min_distance`` (``range``). Two readings on one beam: the nearer.
    ``max_range`` is the longest ``max_distance`` of the readings kept; a beam no reading
    covers reads no return. :class:`Refused` (``invalid``) when no reading is kept. One
    beam per rangefinder: a sonar's ``horizontal_fov`` is not spread over neighbours.
    """
    nearest: dict[int, float] = {}
    max_cm = 0
    dropped = {"orientation": 0, "invalid_signal": 0, "range": 0}
    for m in readings:
        k = int(m.orientation)
        lo, hi, cur = int(m.min_distance), int(m.max_distance), int(m.current_distance)
        if not 0 <= k < YAW_ORIENTATIONS:
            dropped["orientation"] += 1
            continue
        if int(getattr(m, "signal_quality", 0)) == SIGNAL_INVALID:
            dropped["invalid_signal"] += 1
            continue
        if hi <= lo:
            dropped["range"] += 1
            continue
        max_cm = max(max_cm, hi)
        if cur >= hi:
            continue  # no return: the beam stays at max_range unless another reading hits
        j = (3 - k) % YAW_ORIENTATIONS  # FRD yaw 45 k deg -> beam at -45 k deg
        nearest[j] = min(nearest.get(j, math.inf), max(cur, lo) / 100.0)
    if max_cm == 0:
        raise Refused("invalid", "no DISTANCE_SENSOR reading could be used")
    max_range = max_cm / 100.0
    out = np.full(YAW_ORIENTATIONS, max_range)
    for j, r in nearest.items():
        out[j] = r
    scan = _scan(stamp_ns, pose, DISTANCE_SENSOR_ANGLE_MIN, math.pi / 4.0, max_range, out)
    return Converted(scan, _count(**dropped))


def obstacle_distance_to_rangescan(
    distances: Sequence[int],
    *,
    increment: int,
    min_distance: int,
    max_distance: int,
    stamp_ns: int,
    pose: Pose2D,
    increment_f: float = 0.0,
    angle_offset: float = 0.0,
    frame: int = MAV_FRAME_GLOBAL,
    yaw_ned: float | None = None,
) -> Converted:
    """A MAVLink ``OBSTACLE_DISTANCE`` (72 sectors, cm) as a 72-beam scan.

    Sector ``i`` is at ``angle_offset + i * inc`` deg, clockwise, where ``inc`` is
    ``increment_f`` when non-zero (its sign is the direction: negative is
    counter-clockwise), else ``increment`` (uint8, clockwise). With ``frame``
    ``MAV_FRAME_BODY_FRD`` (12) that angle is from the vehicle's front; with
    ``MAV_FRAME_GLOBAL`` (0, the message's default) or ``MAV_FRAME_LOCAL_NED`` (1) it is
    from north, and ``yaw_ned`` (rad, the vehicle's heading clockwise from north, as in
    ATTITUDE.yaw) turns it into the body: ``body = north - yaw``. In damn's frame the
    sector is at ``-(body angle)`` (FRD clockwise -> CCW).

    Values: ``UINT16_MAX`` is unknown / not used: dropped (``unknown``); above
    ``max_distance`` (``max_distance + 1`` is the "no obstacle" code) is no obstacle;
    anything else is an obstacle at that distance (0 is valid: touching). ``max_range`` is
    ``(max_distance + 1)`` cm, the no-obstacle code, so a reading at ``max_distance`` is
    still a return. :class:`Refused`: not 72 values (``length``), no increment
    (``increment``), ``max_distance`` 0 or below ``min_distance`` (``range``), another
    frame (``frame``), north-aligned without ``yaw_ned`` (``heading``), every sector
    unknown (``invalid``).
    """
    d = np.asarray(distances, dtype=np.int64).ravel()
    if d.size != 72:
        raise Refused("length", f"{d.size} distances, OBSTACLE_DISTANCE has 72")
    inc = float(increment_f) if increment_f else float(increment)
    if not (math.isfinite(inc) and inc != 0.0 and math.isfinite(angle_offset)):
        raise Refused("increment", f"increment {increment}, increment_f {increment_f} (deg)")
    if max_distance <= 0 or max_distance < min_distance:
        raise Refused("range", f"min_distance {min_distance}, max_distance {max_distance} (cm)")
    offset = float(angle_offset)
    if frame in NORTH_ALIGNED_FRAMES:
        if yaw_ned is None or not math.isfinite(yaw_ned):
            raise Refused("heading", f"frame {frame} is north-aligned and the heading is unknown")
        offset -= math.degrees(yaw_ned)
    elif frame != MAV_FRAME_BODY_FRD:
        raise Refused("frame", f"frame {frame} is not BODY_FRD (12), GLOBAL (0) or LOCAL_NED (1)")
    unknown = d == UINT16_MAX
    if unknown.all():
        raise Refused("invalid", "every sector is unknown (UINT16_MAX)")
    max_range = (max_distance + 1) / 100.0
    r = np.where(unknown | (d > max_distance), max_range, d / 100.0)
    scan = _scan(stamp_ns, pose, -math.radians(offset), -math.radians(inc), max_range, r)
    return Converted(scan, _count(unknown=int(unknown.sum())))
