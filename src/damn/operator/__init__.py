"""The operator's view (layer 6): watch a running robot, and ask a recording why.

- :mod:`damn.operator.recording` — reading an MCAP recording (``damn record``) sample by sample.
- :mod:`damn.operator.scene` — what a person reads at a glance, as plain geometry: the
  vehicle, its trajectory, scan obstacles, the candidate arcs colored by fused vote, the
  camera footprint; and one arbiter cycle as plot-ready curves.
- :mod:`damn.operator.view` — ``damn view``: the live bus over the Foxglove WebSocket
  protocol (every damn key as a JSON channel, the scene, the vote curves); its parts
  :mod:`~damn.operator.view_channels` (channels and schemas),
  :mod:`~damn.operator.view_scene` (the scene as Foxglove entities) and
  :mod:`~damn.operator.view_layout` (the Foxglove layout).
- :mod:`damn.operator.top` — ``damn top``: a live terminal view of a deployment.
- :mod:`damn.operator.rearbitrate` — ``damn replay F.mcap --rearbitrate``: a recording's
  votes, weight tables and poses through the arbiter cores again, cycle by cycle (a
  package: ``recorded``, what the file holds; ``cores``, the cores rebuilt from the
  reports; ``results``; the re-deciding itself in its ``__init__``).
- :mod:`damn.operator.plot` — ``damn plot F.mcap``: pictures of a run.

``docs/operator.md`` describes the four tools.
"""

from __future__ import annotations
