"""When a sensor reading was taken, from its own stamp, and whether it is still worth using.

A robot's sensors stamp their readings on their own clock: UNIX time, or time since the
autopilot booted (MAVLink says the receiver tells them apart by magnitude). This maps
each source's stamps onto the receiving node's clock and refuses what must not become
a scan (:meth:`Freshness.check`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

UNIX_AFTER_NS = 10**18
"""A stamp above this (2001-09-09) is UNIX time; below, time since the sender booted."""
NS = 1_000_000_000


@dataclass
class Freshness:
    """Per-source stamp checks, all times in ns.

    - A stamp not newer than the source's last accepted one is ``stale`` (a repeat or a
      reordered datagram: a scan is never published twice), unless it went back by more
      than ``reboot_s``: the sender restarted, and its history is forgotten.
    - UNIX stamps are compared with the receiver's clock: older than ``max_age_s`` is
      ``old``, ahead by more than ``future_s`` is ``future``.
    - Boot-time stamps: the offset to the receiver's clock is the smallest
      ``received - stamp`` seen (the least-delayed reading); a reading that arrives more
      than ``max_age_s`` later than that is ``old``.
    """

    max_age_s: float = 0.5
    future_s: float = 0.2
    reboot_s: float = 10.0
    _last: dict[object, int] = field(default_factory=dict)
    _offset: dict[object, int] = field(default_factory=dict)

    def check(self, source: object, stamp_ns: int, now_ns: int) -> tuple[str, int]:
        """``("", when)`` with the reading's time on the receiver's clock, or
        ``(reason, 0)`` for a refused one (nothing is remembered of it)."""
        last = self._last.get(source)
        if last is not None and stamp_ns <= last:
            if last - stamp_ns <= self.reboot_s * NS:
                return "stale", 0
            self._offset.pop(source, None)  # the sender rebooted
        if stamp_ns >= UNIX_AFTER_NS:
            when = stamp_ns
            if now_ns - when > self.max_age_s * NS:
                return "old", 0
            if when - now_ns > self.future_s * NS:
                return "future", 0
        else:
            offset = min(self._offset.get(source, now_ns - stamp_ns), now_ns - stamp_ns)
            when = stamp_ns + offset
            if now_ns - when > self.max_age_s * NS:
                return "old", 0
            self._offset[source] = offset
        self._last[source] = stamp_ns
        return "", when
