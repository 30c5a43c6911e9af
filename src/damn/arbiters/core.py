"""The arbiter-core protocol (layer 5): what any arbitration scheme provides.

A core is pure: no bus, no clock, no asyncio. It declares the vote type it
reads, the command type it writes and its configuration model, keeps one
:class:`~damn.arbiters.store.VoteStore` per arbiter name it answers to, and
once per cycle decides from its stores (:meth:`ArbiterCore.decide`). The
generic :class:`~damn.arbiters.node.ArbiterNode` hosts any list of cores: it
feeds the stores from ``votes/<arbiter>/*`` and ``weights/<arbiter>``, tells
them when a behavior's liveliness token goes away, cycles at a fixed rate or
on arrival, and publishes each decision's commands on ``cmd/<arbiter>``, then
its reports on ``report/<arbiter>``.

Writing a new scheme is writing a subclass::

    class MyCore(ArbiterCore):
        vote_type = MyVotes
        command_type = MyCommand
        config_type = MyConfig            # a CoreConfig subclass

        def decide(self, now_ns, pose):
            rows = self.valid_votes(now_ns, pose)   # (name, vote, weight)
            ...
            return Decision.single(self.name, command_or_none, report, names)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

from damn.clock import NS
from damn.messages import ArbiterReport, BehaviorEntry, Message, Pose2D, VehicleState
from damn.topics import check_name

from .store import Kept, Rules, Status, VoteStore

Weight = Annotated[float, Field(ge=0, allow_inf_nan=False)]
"""A behavior weight: finite and >= 0 (NaN, inf and negative weights are refused on load)."""


class CoreConfig(BaseModel):
    """What every core is configured with (``[arbiters.NAME]`` or ``params`` of a deployment)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    weights: dict[str, Weight] = Field(default_factory=dict)
    default_weight: Weight | None = Field(
        None,
        description="weight of behaviors not in `weights`; unset: 1 while `weights` is empty, "
        "else 0 (a stray sender never counts)",
    )
    max_pose_distance_m: float = Field(2.0, gt=0, allow_inf_nan=False)
    max_pose_heading_rad: float = Field(0.5, gt=0, allow_inf_nan=False)
    future_tolerance_s: float = Field(0.1, ge=0, allow_inf_nan=False)
    report_votes_every: int = Field(
        1, ge=1, description="include each behavior's votes in every k-th report only"
    )
    veto_at_zero_weight: list[str] = Field(
        default_factory=list,
        description="behaviors whose vetoes count even while their weight is 0 (safety "
        "behaviors); any other behavior's veto counts only while its vote does",
    )


@dataclass
class Decision:
    """What one cycle of a core decided.

    ``commands`` maps an arbiter name to the command to publish on
    ``cmd/<name>`` (absent: nothing decided there this cycle); ``reports``
    go to ``report/<report.arbiter>``; ``valid`` names the counted behaviors.
    """

    commands: dict[str, Message] = field(default_factory=dict)
    reports: list[ArbiterReport] = field(default_factory=list)
    valid: list[str] = field(default_factory=list)

    @classmethod
    def single(
        cls, name: str, command: Message | None, report: ArbiterReport, valid: list[str]
    ) -> Decision:
        return cls({name: command} if command is not None else {}, [report], valid)


class ArbiterCore(ABC):
    """Base of every arbitration core. ``__init__`` is pure configuration.

    Subclasses set :attr:`vote_type`, :attr:`command_type`, :attr:`config_type`
    and implement :meth:`decide`; a core answering to several arbiter names
    (the ``drive`` core) overrides :attr:`stores` and :meth:`outputs`.
    """

    vote_type: ClassVar[type[Message]]
    command_type: ClassVar[type[Message]]
    config_type: ClassVar[type[CoreConfig]] = CoreConfig
    pose_sensitive: ClassVar[bool] = True  # vehicle-relative votes are dropped after motion
    #: True when :meth:`decide` depends only on the vote store, the configuration, the
    #: cycle's time and the pose (no state carried from one cycle to the next): then
    #: ``damn replay --rearbitrate`` rebuilds the core from its reports (``core``,
    #: ``config``) and re-decides a recording exactly. A core that keeps state across
    #: cycles (a held target, a map) leaves it False and is listed as not re-decided.
    replayable: ClassVar[bool] = False

    def __init__(self, name: str, config: CoreConfig | dict[str, Any] | None = None) -> None:
        self.name = check_name(name, "arbiter")
        cfg = config if isinstance(config, CoreConfig) else self.config_type(**(config or {}))
        self.config = cfg
        # What every report names (the config is frozen: dumped once, as JSON-like data).
        self._entry = f"{type(self).__module__}:{type(self).__qualname__}"
        self._config_data: dict[str, Any] = cfg.model_dump(mode="json")
        self.seq = 0
        self.store: VoteStore[Any] = VoteStore(
            name,
            self.vote_type,
            weights=dict(cfg.weights),
            default_weight=cfg.default_weight,
            rules=Rules(
                future_tolerance_s=cfg.future_tolerance_s,
                max_pose_distance_m=cfg.max_pose_distance_m,
                max_pose_heading_rad=cfg.max_pose_heading_rad,
                pose_sensitive=self.pose_sensitive,
            ),
            space_check=self.speaks,
        )

    @classmethod
    def from_config(cls, name: str, config: dict[str, Any]) -> ArbiterCore:
        """The core ``name`` from a deployment's ``config`` table (how the arbiter node
        builds ``core = "module:Class"``); a core whose constructor takes more than one
        configuration (the drive core) overrides it."""
        return cls(name, config)

    # -- declarations (wiring) ------------------------------------------------

    @property
    def stores(self) -> list[VoteStore[Any]]:
        """One store per arbiter name this core reads votes for."""
        return [self.store]

    @property
    def parts(self) -> list[ArbiterCore]:
        """The cores this one is made of (itself; the drive core: its turn and speed)."""
        return [self]

    def outputs(self) -> dict[str, type[Message]]:
        """Arbiter name -> command type this core publishes on ``cmd/<name>``."""
        return {self.name: self.command_type}

    def speaks(self, msg: Any) -> bool:
        """Whether a vote is over this core's command space (else its status is ``space``)."""
        return True

    def accepts(self, space: Any) -> str | None:
        """Why a behavior voting over ``space`` (a behavior's declared space) cannot
        count here, or None; used by ``damn check``."""
        return None

    def observe(self, state: VehicleState) -> None:
        """The newest vehicle state (speed, curvature), before a cycle; default: ignored
        (the node passes the pose to :meth:`decide`)."""
        del state  # a core that needs more than the pose overrides this

    # -- deciding -------------------------------------------------------------

    @abstractmethod
    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        """Decide one cycle at ``now_ns`` from the stores, for the vehicle ``pose``."""

    def entries(
        self, now_ns: int, pose: Pose2D | None, *, with_votes: bool = True
    ) -> tuple[list[BehaviorEntry], list[tuple[str, Kept, float]]]:
        """The report lines of every kept vote, and the valid ones as (name, kept, weight)."""
        lines: list[BehaviorEntry] = []
        valid: list[tuple[str, Kept, float]] = []
        store = self.store
        for name, kept, status in store.classify(now_ns, pose):
            w = store.weight_of(name)
            lines.append(self.entry(name, kept, status, w, now_ns, with_votes))
            if status == "valid":
                valid.append((name, kept, w))
        # Processes waiting to take a name over (a hot swap), for this cycle's report.
        self._waiting = [
            self.entry(name, kept, status, store.weight_of(name), now_ns, False)
            for name, kept, status in store.waiting(now_ns, pose)
        ]
        return lines, valid

    def entry(
        self, name: str, kept: Kept, status: Status, weight: float, now_ns: int, with_votes: bool
    ) -> BehaviorEntry:
        """One report line (override to add type-specific fields)."""
        votes = getattr(kept.msg, "votes", b"") if with_votes else b""
        veto = getattr(kept.msg, "veto", b"")
        return BehaviorEntry(
            name=name,
            status=status,
            weight=weight,
            age_s=(now_ns - kept.stamp_ns) / NS,
            votes=votes if isinstance(votes, bytes) else b"",
            instance=kept.instance,
            veto=veto if isinstance(veto, bytes) else b"",
        )

    def vetoes(self, entries: list[BehaviorEntry]) -> list[str]:
        """The behaviors whose vetoes count this cycle, from the cycle's report lines: a
        valid vote's, and a weightless one's (``zero_weight``, or ``unknown``: not in the
        table) when the behavior is in ``veto_at_zero_weight``. A stale, future or moved
        vote vetoes nothing (a veto expires with its vote)."""
        allowed = self.config.veto_at_zero_weight
        weightless = ("zero_weight", "unknown")
        return [
            e.name
            for e in entries
            if e.veto and (e.status == "valid" or (e.status in weightless and e.name in allowed))
        ]

    def report(self, now_ns: int, status: str, **fields: Any) -> ArbiterReport:
        """An ArbiterReport for this cycle with the store's mode and table version."""
        return ArbiterReport(
            arbiter=self.name,
            seq=self.seq,
            stamp_ns=now_ns,
            strategy=str(getattr(self.config, "strategy", "fusion")),
            status=status,
            mode=self.store.mode,
            weights_version=self.store.weights_version,
            candidates=getattr(self, "_waiting", []),
            core=self._entry,
            config=self._config_data,
            **fields,
        )

    def latency(self, now_ns: int, names: list[str]) -> dict[str, float]:
        """Counted behavior -> seconds from its vote's stamp to ``now_ns``."""
        kept = self.store.kept
        return {n: (now_ns - kept[n].stamp_ns) / NS for n in names}
