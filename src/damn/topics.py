"""The key-expression scheme (layer 2). ``docs/protocol.md`` is the authority.

Every key starts with ``damn/<ns>/``; the namespace lets several vehicles share
one Zenoh network. Names (namespace, arbiter, behavior, role) are chunks: they
must be non-empty and free of ``/``, ``*``, ``$``, ``?``, ``#`` and spaces.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "damn"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-+@:=]+$")


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid key chunk, else raise ValueError naming it."""
    if not _CHUNK.fullmatch(name) or name.startswith("@"):
        raise ValueError(
            f"invalid {what} {name!r}: use letters, digits and _ . - + @ : = (no '/', '*', spaces, no leading @)"
        )
    return name


@dataclass(frozen=True, slots=True)
class Topics:
    """Key expressions for one namespace. Methods return concrete keys; the
    ``*_all`` variants return wildcard expressions for subscribing."""

    ns: str = "default"

    def __post_init__(self) -> None:
        check_name(self.ns, "namespace")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.ns}"

    def votes(self, arbiter: str, behavior: str) -> str:
        """Votes of ``behavior`` for ``arbiter``."""
        return f"{self.prefix}/votes/{check_name(arbiter, 'arbiter')}/{check_name(behavior, 'behavior')}"

    def votes_all(self, arbiter: str) -> str:
        return f"{self.prefix}/votes/{check_name(arbiter, 'arbiter')}/*"

    def cmd(self, arbiter: str) -> str:
        """An arbiter's command output (``drive`` carries the combined command)."""
        return f"{self.prefix}/cmd/{check_name(arbiter, 'arbiter')}"

    def report(self, arbiter: str) -> str:
        return f"{self.prefix}/report/{check_name(arbiter, 'arbiter')}"

    def weights(self, arbiter: str) -> str:
        return f"{self.prefix}/weights/{check_name(arbiter, 'arbiter')}"

    @property
    def mode(self) -> str:
        return f"{self.prefix}/mode"

    @property
    def events(self) -> str:
        return f"{self.prefix}/event"

    def state(self, name: str) -> str:
        return f"{self.prefix}/state/{check_name(name)}"

    def sensor(self, name: str) -> str:
        return f"{self.prefix}/sensor/{check_name(name)}"

    @property
    def estop(self) -> str:
        return f"{self.prefix}/estop"

    @property
    def estop_state(self) -> str:
        """Queryable answering the latest EStop (held by the supervisor), so a bridge
        that starts late still learns of a latched e-stop."""
        return f"{self.prefix}/estop/state"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def teleop(self, name: str = "operator") -> str:
        return f"{self.prefix}/teleop/{check_name(name)}"

    def hw(self, device: str, what: str) -> str:
        """A device's low-level interface (``hw/<device>/cmd``, ``hw/<device>/state``):
        what a bridge driver talks to when the "hardware" is the simulator."""
        return f"{self.prefix}/hw/{check_name(device)}/{check_name(what)}"

    @property
    def sim_status(self) -> str:
        return f"{self.prefix}/sim/status"

    def handover(self, role: str, name: str) -> str:
        """Hand-over of a hardware-driving process during a swap (a :class:`Handover`)."""
        return f"{self.prefix}/handover/{check_name(role, 'role')}/{check_name(name)}"

    def alive(self, role: str, name: str) -> str:
        """Liveliness token of one process."""
        return f"{self.prefix}/alive/{check_name(role, 'role')}/{check_name(name)}"

    def alive_all(self, role: str = "*") -> str:
        return f"{self.prefix}/alive/{role}/*"

    def node(self, role: str, name: str) -> str:
        """Status queryable of one process (answers a NodeStatus)."""
        return f"{self.prefix}/node/{check_name(role, 'role')}/{check_name(name)}"

    def node_all(self) -> str:
        return f"{self.prefix}/node/*/*"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def last_chunk(self, key: str) -> str:
        """The final chunk of a key (the behavior of a votes key, the name of an alive key)."""
        return key.rsplit("/", 1)[-1]


VOTES = ("Votes", "TurnVotes", "SpeedVotes", "GridVotes", "RegionVotes", "UtilityVotes")
COMMANDS = ("Command", "TurnCommand", "SpeedCommand", "DriveCommand", "PanTiltCommand")
STATES = ("VehicleState", "HeadState")

CARRIES: dict[str, tuple[str, ...]] = {
    "votes/*/*": VOTES,
    "cmd/*": COMMANDS,
    "report/*": ("ArbiterReport",),
    "weights/*": ("WeightTable",),
    "mode": ("ModeState",),
    "event": ("ModeEvent",),
    "state/*": STATES,
    "estop": ("EStop",),
    "clock": ("ClockTick",),
    "teleop/*": ("TeleopCommand",),
    "hw/*/cmd": COMMANDS,
    "hw/*/state": STATES,
    "sim/status": ("SimStatus",),
    "handover/*/*": ("Handover",),
}
"""The message types (``type`` tags) each key of the scheme carries, by the key after
``damn/<ns>/``; a key not listed (a sensor, a package's own) may carry any type."""


def carried_by(key: str) -> tuple[str, ...] | None:
    """The types concrete ``key`` (``damn/<ns>/...``) carries, None if any may."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    rest = parts[2]
    return next((types for pat, types in CARRIES.items() if keyexpr_matches(pat, rest)), None)


def keyexpr_matches(pattern: str, key: str) -> bool:
    """Whether concrete ``key`` is matched by ``pattern`` (Zenoh ``*`` and ``**``).

    ``*`` matches exactly one non-empty chunk, ``**`` zero or more chunks; as in
    Zenoh, neither matches a verbatim chunk (one starting with ``@``).
    """
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    head = p[0]
    if head == "**":
        return any(
            _match(p[1:], k[i:])
            for i in range(len(k) + 1)
            if not any(c.startswith("@") for c in k[:i])
        )
    if not k:
        return False
    if head == k[0]:
        return _match(p[1:], k[1:])
    if k[0].startswith("@"):
        return False
    if head == "*":
        return _match(p[1:], k[1:])
    if "*" in head or "$*" in head:
        rx = "^" + ".*".join(re.escape(part) for part in head.replace("$*", "*").split("*")) + "$"
        return re.match(rx, k[0]) is not None and _match(p[1:], k[1:])
    return False
