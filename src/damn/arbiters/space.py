"""Command fusion over any command space (layer 5): :class:`Votes` in, one :class:`Command`
out, the space a parameter of the configuration.

``SpaceCore`` is the paper's turn arbiter for a space of any number of axes of any
registered kind (:mod:`damn.kinds`): the normalized weighted sum of the valid votes,
separable Gaussian smoothing and the sub-bin peak (:func:`damn.fusion.fuse_nd`). A
deployment hosts it with no code of its own::

    [[process]]
    name = "helm"
    entry = "damn.arbiters:ArbiterNode"
    params.core = "damn.arbiters.space:SpaceCore"
    params.config.space = [
        { kind = "heading", lo = -3.1416, hi = 3.1416, n = 73 },
        { kind = "speed", lo = 0.0, hi = 3.0, n = 7 },
    ]

and behaviors voting over the same axes (:class:`damn.behavior.Behavior` with
``space=...``). A package that needs another rule subclasses it (or
:class:`~damn.arbiters.core.ArbiterCore`) and overrides :meth:`SpaceCore.fuse`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from damn.fusion import FusionResultND, fuse_nd
from damn.messages import (
    BehaviorEntry,
    Command,
    Message,
    Pose2D,
    SpaceSpec,
    Votes,
    axes_of,
    pack_f32,
    pack_mask,
    unpack_mask,
)
from damn.spaces import Space

from .core import ArbiterCore, CoreConfig, Decision


class Axis(BaseModel):
    """One axis of the configured space: ``n`` options of ``kind`` from ``lo`` to ``hi``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: str
    lo: float = Field(allow_inf_nan=False)
    hi: float = Field(allow_inf_nan=False)
    n: int = Field(ge=2, le=100_000)


class SpaceConfig(CoreConfig):
    """The space (its axes, in order), the smoothing and the interpolation."""

    space: list[Axis] = Field(min_length=1, max_length=4)
    smoothing_sigma_bins: float | list[float] = Field(
        1.0, description="one width (bins) for every axis, or one per axis; 0: none"
    )
    interpolate: bool = True

    @field_validator("space")
    @classmethod
    def _a_space(cls, axes: list[Axis]) -> list[Axis]:
        Space.of([a.model_dump() for a in axes])  # registered kinds, lo < hi, no kind twice
        return axes


class SpaceCore(ArbiterCore):
    """Fuses :class:`Votes` over the configured space; publishes a :class:`Command` whose
    ``values`` name each axis' kind, on ``cmd/<name>``."""

    vote_type: ClassVar[type[Message]] = Votes
    command_type: ClassVar[type[Message]] = Command
    config_type: ClassVar[type[CoreConfig]] = SpaceConfig
    replayable = True  # a pure function of the store, the config, the time and the pose
    config: Any  # a SpaceConfig (a subclass may configure its space otherwise)

    def __init__(self, name: str, config: CoreConfig | dict[str, Any] | None = None) -> None:
        super().__init__(name, config)
        self.space = self.make_space()
        self.axes: list[SpaceSpec] = axes_of(self.space)
        sigma = self.config.smoothing_sigma_bins
        self.sigma: float | tuple[float, ...] = (
            tuple(sigma) if isinstance(sigma, list) else float(sigma)
        )
        if isinstance(self.sigma, tuple) and len(self.sigma) != len(self.axes):
            raise ValueError(
                f"arbiter {name!r}: smoothing_sigma_bins has {len(self.sigma)} widths for "
                f"{len(self.axes)} axes"
            )

    def make_space(self) -> Space:
        """The command space, from the configuration (called once, in ``__init__``)."""
        return Space.of([a.model_dump() for a in self.config.space])

    def command(self, values: dict[str, float], now_ns: int) -> Message:
        """The command message of a decision: ``values`` by kind (override for another
        message, e.g. the joint core's DriveCommand)."""
        return Command(source=self.name, seq=self.seq, stamp_ns=now_ns, values=values)

    def speaks(self, msg: Votes) -> bool:
        return msg.axes == self.axes

    def accepts(self, space: object) -> str | None:
        try:
            theirs = axes_of(Space.of(space))
        except ValueError:
            theirs = None
        if theirs == self.axes:
            return None
        return f"votes over {space}, not arbiter {self.name!r}'s {self.space}"

    def fuse(
        self,
        votes: np.ndarray[Any, Any],
        weights: list[float],
        veto: np.ndarray[Any, Any] | None = None,
    ) -> FusionResultND:
        """The fusion of one cycle: ``votes`` (N, *shape) of the valid behaviors, their
        weights, and the options vetoed (a bool mask of the shape, or None); override for
        another rule over the same space (it must never choose a vetoed option)."""
        c = self.config
        return fuse_nd(
            self.space, votes, weights, sigma_bins=self.sigma, interpolate=c.interpolate, veto=veto
        )

    def safe_command(self, now_ns: int) -> Message | None:
        """What to send when every option is vetoed (None: nothing; the joint core: a stop)."""
        return None

    def _veto(self, entries: list[BehaviorEntry]) -> np.ndarray[Any, Any] | None:
        """The union of the vetoes that count this cycle (:meth:`vetoes`), or None."""
        names = self.vetoes(entries)
        if not names:
            return None
        mask = np.zeros(self.space.n, dtype=bool)
        for name in names:
            mask |= unpack_mask(self.store.kept[name].msg.veto, self.space.n)
        return mask.reshape(self.space.shape) if mask.any() else None

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        self.seq += 1
        entries, valid = self.entries(now_ns, pose)
        if not valid:
            rep = self.report(now_ns, "no_valid_votes", behaviors=entries, axes=self.axes)
            return Decision.single(self.name, None, rep, [])
        names = [n for n, *_ in valid]
        votes = np.stack([kept.msg.array() for _, kept, _ in valid])
        veto = self._veto(entries)
        vetoed = pack_mask(veto) if veto is not None else b""
        if veto is not None and veto.all():
            rep = self.report(
                now_ns, "all_vetoed", behaviors=entries, axes=self.axes, vetoed=vetoed
            )
            safe = self.safe_command(now_ns)
            return Decision.single(self.name, safe, rep, [])
        r = self.fuse(votes, [w for *_, w in valid], veto)
        values = dict(zip(self.space.kinds, r.command, strict=True))
        cmd = self.command(values, now_ns)
        rep = self.report(
            now_ns,
            "ok",
            behaviors=entries,
            axes=self.axes,
            weighted=pack_f32(r.weighted.ravel()),
            smoothed=pack_f32(r.smoothed.ravel()),
            chosen_index=list(r.peak_index),
            decision=values,
            latency_s=self.latency(now_ns, names),
            vetoed=vetoed,
        )
        return Decision({self.name: cmd}, [rep], names)
