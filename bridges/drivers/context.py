"""What a device driver may use of its bridge: :class:`DriverContext`.

A bridge hands its driver ``open(bridge)``; the driver keeps only a
:class:`DriverContext` made from it (:meth:`DriverContext.of`): the bridge's
name (task names, log lines), its logger, its clock (state stamps, the poll
loop), and whether a replacement bridge has taken over the device (then close
leaves the device as it is). A vehicle bridge hands its drivers a
:class:`VehicleDriverContext` (a DriverContext with the bus, the topics, the
limits, the rate and the status). Both are defined with the bridges that build
them (:mod:`damn.gate.drivers`, :mod:`damn.bridge`); tests build them directly.
"""

from __future__ import annotations

from damn.bridge import VehicleDriverContext
from damn.gate import DriverContext

__all__ = ["DriverContext", "VehicleDriverContext"]
