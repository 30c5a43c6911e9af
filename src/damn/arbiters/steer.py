"""The paper's first scheme: turn and speed arbitration over 1-D spaces (layer 5).

:class:`TurnCore` fuses :class:`~damn.messages.TurnVotes` over curvature bins,
:class:`SpeedCore` takes the minimum of the behaviors' maximum speeds (or fuses
votes over speed bins), and :class:`DriveCore` runs one of each on one cycle and
also publishes the :class:`~damn.messages.DriveCommand` the vehicle bridge
drives by. All are pure cores hosted by :class:`~damn.arbiters.node.ArbiterNode`.

Strategies: ``fusion`` (the paper: normalized weighted sum, smoothing,
sub-bin interpolation), ``priority`` (the highest-priority valid behavior wins
with its own best option: subsumption / twist_mux semantics) and ``average``
(weighted mean of each behavior's preferred command: motor-schema vector
averaging, which the paper criticizes). The last two are baselines.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

import damn.fusion as fusion
from damn.clock import NS
from damn.messages import (
    ArbiterReport,
    BehaviorEntry,
    DriveCommand,
    Message,
    Pose2D,
    SpeedCommand,
    SpeedVotes,
    TurnCommand,
    TurnVotes,
    pack_f32,
    pack_mask,
    space_spec,
    unpack_mask,
)
from damn.spaces import CommandSpace, curvature_space, speed_space

from .core import ArbiterCore, CoreConfig, Decision
from .store import Kept, Status, VoteStore

Strategy = Literal["fusion", "priority", "average"]


class ArbiterConfig(CoreConfig):
    """Configuration of a turn or speed core (also the ``[arbiters.NAME]`` table)."""

    strategy: Strategy = "fusion"
    bins: int = Field(51, ge=3, le=100_000)
    max_curvature: float = Field(0.125, gt=0, allow_inf_nan=False, description="1/m; +-this")
    max_speed: float = Field(2.0, gt=0, allow_inf_nan=False, description="m/s; top of the space")
    min_speed: float = Field(
        0.0, le=0, allow_inf_nan=False, description="m/s; bottom of the space, < 0 allows reverse"
    )
    speed_mode: Literal["min_of_max", "bins"] = "min_of_max"
    smoothing_sigma_bins: float = Field(1.0, ge=0, allow_inf_nan=False)
    interpolate: bool = True
    priorities: dict[str, float] = Field(default_factory=dict)

    def model_post_init(self, __context: Any) -> None:
        for name, p in self.priorities.items():
            if not np.isfinite(p):
                raise ValueError(f"priorities.{name} must be finite, got {p}")


@dataclass
class CycleResult:
    """What one 1-D cycle decided: the command value (None: no valid votes) and the report."""

    command: float | None
    report: ArbiterReport
    valid: list[str] = field(default_factory=list)


class _Core1D(ArbiterCore):
    replayable = True  # a pure function of the store, the config, the time and the pose
    """Shared by the turn and speed cores: a 1-D space, ``offer``/``cycle`` helpers."""

    config: ArbiterConfig
    config_type = ArbiterConfig
    space: CommandSpace
    axis: str  # the name of the command value in reports' ``decision``

    def __init__(self, name: str, config: ArbiterConfig | dict[str, Any] | None = None) -> None:
        super().__init__(name, config)
        self.spec = space_spec(self.space)

    @property
    def latest(self) -> dict[str, Kept]:
        """The kept vote per behavior (the store's)."""
        return self.store.kept

    def offer(self, msg: Any, now_ns: int) -> str | None:
        """Offer a decoded vote as if it came on its own key; the refusal reason, or None."""
        return self.store.offer(f"votes/{self.name}/{msg.header.source}", msg, now_ns)

    def forget(self, behavior: str, now_ns: int) -> bool:
        return self.store.forget(behavior, now_ns)

    def accepts(self, space: Any) -> str | None:
        mine = self.space
        if (space.kind, space.n, space.lo, space.hi) == (mine.kind, mine.n, mine.lo, mine.hi):
            return None
        return (
            f"votes over {space.kind} n={space.n} [{space.lo:g}, {space.hi:g}] but arbiter "
            f"{self.name!r} uses {mine.kind} n={mine.n} [{mine.lo:g}, {mine.hi:g}]"
        )

    def cycle(self, now_ns: int, pose: Pose2D | None) -> CycleResult:
        raise NotImplementedError

    def command_message(self, value: float, now_ns: int) -> Message:
        raise NotImplementedError

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        r = self.cycle(now_ns, pose)
        cmd = self.command_message(r.command, now_ns) if r.command is not None else None
        return Decision.single(self.name, cmd, r.report, r.valid)

    def _finish(self, now_ns: int, command: float, names: list[str], **fields: Any) -> CycleResult:
        chosen = int(fields.get("chosen_bin", -1))
        report = self.report(
            now_ns,
            "ok",
            command=float(command),
            latency_s=self.latency(now_ns, names),
            decision={self.axis: float(command)},
            chosen_index=[chosen] if chosen >= 0 else [],
            **fields,
        )
        return CycleResult(float(command), report, names)


class TurnCore(_Core1D):
    """Turn arbitration over a curvature space (pure; no I/O)."""

    vote_type = TurnVotes
    command_type = TurnCommand
    axis = "curvature"

    def __init__(self, name: str, config: ArbiterConfig | dict[str, Any] | None = None) -> None:
        cfg = config if isinstance(config, ArbiterConfig) else ArbiterConfig(**(config or {}))
        self.space = curvature_space(cfg.bins, cfg.max_curvature)
        super().__init__(name, cfg)
        self.store.keep_rows(self.space.n)  # votes as rows of one matrix, converted once
        self.fuser = fusion.Fuser(
            self.space, sigma_bins=cfg.smoothing_sigma_bins, interpolate=cfg.interpolate
        )

    def speaks(self, msg: Any) -> bool:
        return bool(msg.space == self.spec)

    def command_message(self, value: float, now_ns: int) -> Message:
        return TurnCommand(source=self.name, seq=self.seq, stamp_ns=now_ns, curvature=value)

    def cycle(self, now_ns: int, pose: Pose2D | None) -> CycleResult:
        """Decide one command from the kept votes at time ``now_ns``."""
        self.seq += 1
        cfg = self.config
        with_votes = self.seq % cfg.report_votes_every == 0
        entries, valid = self.entries(now_ns, pose, with_votes=with_votes)
        if not valid:
            return CycleResult(
                None, self.report(now_ns, "no_valid_votes", space=self.spec, behaviors=entries)
            )
        names = [n for n, _, _ in valid]
        weights = [w for _, _, w in valid]
        veto = self._veto(entries)
        # The rows of the counted votes: checked (finite, in [-1, +1], over this space) and
        # converted to float64 once per vote, when first counted.
        votes = self.store.matrix([k for _, k, _ in valid])
        w_arr = np.asarray(weights)
        vetoed = pack_mask(veto) if veto is not None else b""
        if veto is not None and veto.all():
            return CycleResult(
                None,
                self.report(
                    now_ns, "all_vetoed", space=self.spec, behaviors=entries, vetoed=vetoed
                ),
            )
        if cfg.strategy == "fusion":
            if veto is None:
                result = self.fuser.fuse_valid(votes, w_arr)  # valid weights are finite, > 0
            else:
                result = self.fuser.fuse_vetoed(votes, w_arr, veto)
            command, chosen = result.command, result.peak_index
            weighted, smoothed = result.weighted, result.smoothed
        elif cfg.strategy == "priority":
            prios = [cfg.priorities.get(n, weights[i]) for i, n in enumerate(names)]
            winner = fusion.priority_select(prios)
            row = votes[winner] if veto is None else np.where(veto, -np.inf, votes[winner])
            chosen = fusion.best_option(row)
            command = float(self.space.values[chosen])
            weighted = smoothed = fusion.weighted_sum(votes, w_arr)
        else:  # average
            preferred = fusion.preferred_commands(self.space, votes)
            command = fusion.weighted_average_command(preferred, w_arr)
            chosen = self.space.nearest_index(command)
            if veto is not None and veto[chosen]:  # the nearest option allowed
                allowed = np.flatnonzero(~veto)
                chosen = int(allowed[np.argmin(np.abs(allowed - chosen))])
                command = float(self.space.values[chosen])
            weighted = smoothed = fusion.weighted_sum(votes, w_arr)
        return self._finish(
            now_ns,
            command,
            names,
            space=self.spec,
            behaviors=entries,
            weighted=pack_f32(weighted),
            smoothed=pack_f32(smoothed),
            chosen_bin=int(chosen),
            vetoed=vetoed,
        )

    def _veto(self, entries: list[BehaviorEntry]) -> NDArray[np.bool_] | None:
        """The union of the vetoes that count this cycle (:meth:`vetoes`), or None."""
        names = self.vetoes(entries)
        if not names:
            return None
        n = self.space.n
        mask = np.zeros(n, dtype=bool)
        for name in names:
            mask |= unpack_mask(self.store.kept[name].msg.veto, n)
        return mask if mask.any() else None


class SpeedCore(_Core1D):
    """Speed arbitration: min of each behavior's max speed, or fusion over speed bins."""

    vote_type = SpeedVotes
    command_type = SpeedCommand
    axis = "speed"
    pose_sensitive = False  # a speed limit does not depend on where the vehicle is

    def __init__(self, name: str, config: ArbiterConfig | dict[str, Any] | None = None) -> None:
        cfg = config if isinstance(config, ArbiterConfig) else ArbiterConfig(**(config or {}))
        self.space = speed_space(cfg.bins, cfg.max_speed, cfg.min_speed)
        super().__init__(name, cfg)
        if cfg.speed_mode == "bins":
            self.store.keep_rows(self.space.n)
        self.fuser = fusion.Fuser(
            self.space, sigma_bins=cfg.smoothing_sigma_bins, interpolate=cfg.interpolate
        )

    def speaks(self, msg: Any) -> bool:
        # min-of-max needs a max_speed; vote-over-bins needs votes over this very space.
        if self.config.speed_mode == "bins":
            return bool(msg.space == self.spec)
        return msg.max_speed is not None

    def accepts(self, space: Any) -> str | None:
        return super().accepts(space) if self.config.speed_mode == "bins" else None

    def command_message(self, value: float, now_ns: int) -> Message:
        return SpeedCommand(source=self.name, seq=self.seq, stamp_ns=now_ns, speed=value)

    def entry(
        self, name: str, kept: Kept, status: Status, weight: float, now_ns: int, with_votes: bool
    ) -> BehaviorEntry:
        msg: SpeedVotes = kept.msg
        return BehaviorEntry(
            name=name,
            status=status,
            weight=weight,
            age_s=(now_ns - kept.stamp_ns) / NS,
            votes=msg.votes,
            max_speed=msg.max_speed,
            instance=kept.instance,
        )

    def cycle(self, now_ns: int, pose: Pose2D | None) -> CycleResult:
        self.seq += 1
        cfg = self.config
        entries, valid = self.entries(now_ns, pose)
        if not valid:
            return CycleResult(
                None, self.report(now_ns, "no_valid_votes", space=self.spec, behaviors=entries)
            )
        names = [n for n, _, _ in valid]
        extra: dict[str, Any] = {}
        if cfg.speed_mode == "bins":
            result = self.fuser.fuse_valid(
                self.store.matrix([k for _, k, _ in valid]),
                np.asarray([w for _, _, w in valid]),
            )
            command = result.command
            extra = {
                "weighted": pack_f32(result.weighted),
                "smoothed": pack_f32(result.smoothed),
                "chosen_bin": result.peak_index,
            }
        else:
            best = fusion.min_of_max([k.msg.max_speed for _, k, _ in valid])
            assert best is not None
            # A negative maximum asks to reverse; only as far as this arbiter allows.
            command = min(max(best, cfg.min_speed), cfg.max_speed)
        return self._finish(now_ns, command, names, space=self.spec, behaviors=entries, **extra)


class DriveCore(ArbiterCore):
    """A turn core and a speed core on one cycle, plus the vehicle's DriveCommand.

    Publishes ``cmd/<turn>``, ``cmd/<speed>`` and, whenever the turn core
    decided, ``cmd/drive`` (speed 0 while no speed vote is valid), and both
    cores' reports. When the counted vetoes forbid every curvature (the turn
    report's status ``all_vetoed``), ``cmd/drive`` is the safe command, a stop
    (curvature 0, speed 0). The DriveCommand's ``source`` is this core's name.
    """

    vote_type = TurnVotes
    command_type = DriveCommand
    replayable = True

    def __init__(
        self,
        name: str,
        turn: ArbiterConfig | dict[str, Any] | None = None,
        speed: ArbiterConfig | dict[str, Any] | None = None,
        *,
        turn_name: str = "turn",
        speed_name: str = "speed",
        output: str = "drive",
    ) -> None:
        self.turn = TurnCore(turn_name, turn)
        self.speed = SpeedCore(speed_name, speed)
        super().__init__(name, self.turn.config)
        self.output = output

    @classmethod
    def from_config(cls, name: str, config: dict[str, Any]) -> DriveCore:
        """``config``: ``turn`` and ``speed`` (each an ArbiterConfig table), and the
        names ``turn_name``, ``speed_name`` and ``output`` (defaults turn, speed, drive)."""
        extra = set(config) - {"turn", "speed", "turn_name", "speed_name", "output"}
        if extra:
            raise ValueError(
                f"drive core {name!r}: unknown config keys {sorted(extra)} (turn, speed, "
                "turn_name, speed_name, output)"
            )
        return cls(
            name,
            config.get("turn"),
            config.get("speed"),
            turn_name=config.get("turn_name", "turn"),
            speed_name=config.get("speed_name", "speed"),
            output=config.get("output", "drive"),
        )

    @property
    def stores(self) -> list[VoteStore[Any]]:
        return [self.turn.store, self.speed.store]

    @property
    def parts(self) -> list[ArbiterCore]:
        """The cores this one combines."""
        return [self.turn, self.speed]

    def outputs(self) -> dict[str, type[Message]]:
        return {
            self.turn.name: TurnCommand,
            self.speed.name: SpeedCommand,
            self.output: DriveCommand,
        }

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        self.seq += 1
        t = self.turn.decide(now_ns, pose)
        s = self.speed.decide(now_ns, pose)
        commands = {**t.commands, **s.commands}
        turn_cmd = t.commands.get(self.turn.name)
        if isinstance(turn_cmd, TurnCommand):
            speed_cmd = s.commands.get(self.speed.name)
            commands[self.output] = DriveCommand(
                source=self.name,
                seq=self.seq,
                stamp_ns=now_ns,
                curvature=turn_cmd.curvature,
                speed=speed_cmd.speed if isinstance(speed_cmd, SpeedCommand) else 0.0,
            )
        elif t.reports and t.reports[0].status == "all_vetoed":  # the safe command: stop
            commands[self.output] = DriveCommand(
                source=self.name, seq=self.seq, stamp_ns=now_ns, curvature=0.0, speed=0.0
            )
        return Decision(commands, t.reports + s.reports, t.valid)
