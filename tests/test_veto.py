"""Vetoes: the turn arbiter never chooses a forbidden curvature, whatever the weights; a veto
expires with its vote, counts at weight 0 only for the behaviors allowed, and a malformed
one is refused and counted without touching the other behaviors' votes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from damn.arbiters import DriveCore, SpaceCore, TurnCore
from damn.arbiters.joint import JointCore
from damn.behavior import Ballot, Inputs, TurnBehavior
from damn.fusion import AllVetoed, Fuser, fuse_nd
from damn.messages import (
    Command,
    DriveCommand,
    GridVotes,
    Pose2D,
    TurnCommand,
    TurnVotes,
    VoteHeader,
    Votes,
    encode,
    pack_f32,
    pack_mask,
    space_spec,
    unpack_mask,
)
from damn.spaces import CommandSpace, Space, bump, curvature_space, speed_space

pytestmark = pytest.mark.unit

NS = 1_000_000_000
T0 = 1_800_000_000 * NS
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)
SPACE = curvature_space(51, 0.5)


def vote(name: str, votes: np.ndarray, veto: np.ndarray | None = None, **kw: float) -> TurnVotes:
    return TurnVotes(
        header=VoteHeader(source=name, seq=1, stamp_ns=T0, pose=ORIGIN, **kw),
        space=space_spec(SPACE),
        votes=pack_f32(votes),
        veto=pack_mask(veto) if veto is not None else b"",
    )


def offer(core: TurnCore, *votes: TurnVotes, at: int = T0) -> None:
    for v in votes:
        assert core.store.offer(f"votes/turn/{v.header.source}", v, at) is None


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    strategy=st.sampled_from(["fusion", "priority", "average"]),
    vetoed=st.floats(0.0, 0.95),
)
def test_the_chosen_option_is_never_vetoed(seed: int, n: int, strategy: str, vetoed: float) -> None:
    rng = np.random.default_rng(seed)
    core = TurnCore("turn", {"bins": 51, "max_curvature": 0.5, "strategy": strategy})
    veto = rng.random(51) < vetoed
    veto[rng.integers(51)] = False  # at least one option allowed
    for i in range(n):
        v = rng.uniform(-1, 1, 51)
        offer(core, vote(f"b{i}", v, veto if i == 0 else None))
    d = core.decide(T0, ORIGIN)
    cmd = d.commands["turn"]
    assert isinstance(cmd, TurnCommand)
    (rep,) = d.reports
    assert not veto[rep.chosen_bin]
    assert not veto[SPACE.nearest_index(cmd.curvature)]
    assert np.array_equal(unpack_mask(rep.vetoed, 51), veto)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6))
def test_without_vetoes_the_choice_is_todays_bit_for_bit(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    fuser = Fuser(SPACE)
    votes, w = rng.uniform(-1, 1, (n, 51)), rng.uniform(0.1, 1.0, n)
    a = fuser.fuse_valid(votes, w)
    b = fuser.fuse_vetoed(votes, w, np.zeros(51, dtype=bool))
    assert (a.command, a.peak_index, a.peak_position) == (b.command, b.peak_index, b.peak_position)


def test_a_veto_holds_against_any_weight_and_the_offset_stays_off_it() -> None:
    """avoid at weight 0.1 vetoes the left arcs; seek_goal at weight 1.0 wants hard left."""
    left = SPACE.values > 0.05
    avoid = np.where(left, -1.0, 0.5)
    seek = bump(SPACE, 0.3, 0.1)
    free = TurnCore(
        "turn", {"bins": 51, "max_curvature": 0.5, "weights": {"avoid": 0.1, "seek": 1}}
    )
    offer(free, vote("avoid", avoid), vote("seek", seek))
    outvoted = free.decide(T0, ORIGIN).commands["turn"]
    assert isinstance(outvoted, TurnCommand)
    assert outvoted.curvature > 0.05  # without the veto, the weights drive into the left arcs
    core = TurnCore(
        "turn", {"bins": 51, "max_curvature": 0.5, "weights": {"avoid": 0.1, "seek": 1}}
    )
    offer(core, vote("avoid", avoid, left), vote("seek", seek))
    d = core.decide(T0, ORIGIN)
    cmd = d.commands["turn"]
    assert isinstance(cmd, TurnCommand)
    assert cmd.curvature <= float(SPACE.values[~left].max())  # never into the vetoed arcs
    smoothed = np.frombuffer(d.reports[0].smoothed, dtype="<f4")
    allowed = np.flatnonzero(~left)
    assert d.reports[0].chosen_bin == allowed[np.argmax(smoothed[allowed])]


def test_a_veto_counts_at_weight_0_only_when_allowed_and_expires_with_its_vote() -> None:
    right = SPACE.values < -0.05
    plain = TurnCore("turn", {"bins": 51, "max_curvature": 0.5, "weights": {"seek": 1.0}})
    allowed = TurnCore(
        "turn",
        {
            "bins": 51,
            "max_curvature": 0.5,
            "weights": {"seek": 1.0},
            "veto_at_zero_weight": ["guard"],
        },
    )
    for core in (plain, allowed):
        offer(core, vote("guard", np.zeros(51), right), vote("seek", bump(SPACE, -0.3, 0.1)))
    a = plain.decide(T0, ORIGIN).commands["turn"]
    b = allowed.decide(T0, ORIGIN).commands["turn"]
    assert isinstance(a, TurnCommand)
    assert isinstance(b, TurnCommand)
    assert a.curvature == pytest.approx(-0.3, abs=0.01)  # guard at weight 0: no say at all
    assert b.curvature >= -0.05  # allowed: its veto holds
    later = allowed.decide(T0 + 2 * NS, ORIGIN)  # guard's vote (ttl 1 s) is stale now
    assert later.commands == {}  # so is seek's: nothing counts, nothing vetoes
    assert later.reports[0].vetoed == b""


def test_every_option_vetoed_sends_the_safe_command() -> None:
    core = DriveCore("drive", {"bins": 51, "max_curvature": 0.5}, {"max_speed": 1.5})
    v = vote("avoid", np.zeros(51), np.ones(51, dtype=bool))
    assert core.turn.store.offer("votes/turn/avoid", v, T0) is None
    d = core.decide(T0, ORIGIN)
    assert "turn" not in d.commands
    stop = d.commands["drive"]
    assert isinstance(stop, DriveCommand)
    assert (stop.curvature, stop.speed) == (0.0, 0.0)
    assert d.reports[0].status == "all_vetoed"
    with pytest.raises(AllVetoed):
        Fuser(SPACE).fuse_vetoed(np.zeros((1, 51)), [1.0], np.ones(51, dtype=bool))


@pytest.mark.parametrize(
    ("veto", "reason"),
    [(b"\x01" * 6, "length"), (b"\x01" * 8, "length"), (b"\x00" * 6 + b"\xf0", "range")],
)
def test_a_malformed_veto_is_refused_and_counted_the_others_unaffected(
    veto: bytes, reason: str
) -> None:
    core = TurnCore("turn", {"bins": 51, "max_curvature": 0.5})
    bad = vote("avoid", np.zeros(51))
    bad_data = encode(TurnVotes(header=bad.header, space=bad.space, votes=bad.votes, veto=veto))
    good = encode(vote("seek", bump(SPACE, 0.2, 0.1)))
    refused: list[str] = []
    core.store.on_bad = lambda key, e: refused.append(f"{key}: {e.reason}")
    core.store.ingest([("votes/turn/avoid", bad_data), ("votes/turn/seek", good)], T0)
    assert refused == [f"votes/turn/avoid: {reason}"]
    assert core.store.counters()["accepted"] == 1
    d = core.decide(T0, ORIGIN)
    assert [b.name for b in d.reports[0].behaviors] == ["seek"]
    cmd = d.commands["turn"]
    assert isinstance(cmd, TurnCommand)
    assert cmd.curvature == pytest.approx(0.2, abs=0.01)


class Guard(TurnBehavior):
    def vote(self, inputs: Inputs) -> Ballot:
        return Ballot(np.zeros(self.space.n), self.space.values > 0)


def test_a_behavior_vetoes_by_returning_a_ballot() -> None:
    b = Guard("guard", bins=51, max_curvature=0.5)
    header = VoteHeader(source="guard", seq=1, stamp_ns=T0, pose=ORIGIN)
    msg = b.build(header, b.vote(Inputs()))
    assert isinstance(msg, TurnVotes)
    assert np.array_equal(unpack_mask(msg.veto, 51), SPACE.values > 0)
    with pytest.raises(ValueError, match=r"vetoed a mask of shape \(50,\)"):
        b.build(header, Ballot(np.zeros(51), np.zeros(50, dtype=bool)))


def test_avoid_vetoes_the_arcs_blocked_within_its_veto_distance() -> None:
    from behaviors.avoid import AvoidObstacles

    from damn.messages import RangeScan

    n = 181
    ranges = np.full(n, 30.0, dtype=np.float32)
    ranges[80:101] = 2.0  # a wall 2 m ahead
    scan = RangeScan(
        stamp_ns=T0,
        pose=ORIGIN,
        angle_min=-np.pi / 2,
        angle_increment=np.pi / (n - 1),
        max_range=30.0,
        ranges=ranges.tobytes(),
    )
    plain = AvoidObstacles("avoid", bins=51, max_curvature=0.5)
    assert isinstance(plain.vote(Inputs(scan=scan, state=None)), np.ndarray)  # no veto by default
    b = AvoidObstacles("avoid", bins=51, max_curvature=0.5, veto_distance=1.8)
    ballot = b.vote(Inputs(scan=scan, state=None))
    assert isinstance(ballot, Ballot)
    d, _ = b.free_distances(Inputs(scan=scan, state=None)) or (None, None)
    assert d is not None
    assert np.array_equal(ballot.veto, d <= 1.8)
    assert ballot.veto[25]  # straight ahead: the wall at 2 m, a 0.45 m disc
    assert not ballot.veto.all()


# --------------------------------------------------------------------------- any space


SPACE3 = Space((curvature_space(7, 0.2), speed_space(5, 2.0), CommandSpace("pan", -1.0, 1.0, 4)))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 4), share=st.floats(0.0, 0.95))
def test_fuse_nd_never_chooses_a_vetoed_option(seed: int, n: int, share: float) -> None:
    rng = np.random.default_rng(seed)
    votes, w = rng.uniform(-1, 1, (n, *SPACE3.shape)), rng.uniform(0.1, 1.0, n)
    veto = rng.random(SPACE3.shape) < share
    veto[tuple(rng.integers(k) for k in SPACE3.shape)] = False
    r = fuse_nd(SPACE3, votes, w, veto=veto)
    assert not veto[r.peak_index]
    allowed = np.where(veto, -np.inf, r.smoothed)
    assert r.score == allowed.max()  # the best option not vetoed
    for k, (i, f) in enumerate(zip(r.peak_index, r.peak_position, strict=True)):
        step = 1 if f > i else -1 if f < i else 0
        if step:  # an offset only toward an option that is not vetoed
            assert not veto[(*r.peak_index[:k], i + step, *r.peak_index[k + 1 :])]
    plain = fuse_nd(SPACE3, votes, w)
    none = fuse_nd(SPACE3, votes, w, veto=np.zeros(SPACE3.shape, dtype=bool))
    assert (plain.command, plain.peak_index) == (none.command, none.peak_index)


def test_the_space_and_joint_cores_honour_vetoes_and_stop_when_all_are() -> None:
    table = [
        {"kind": "curvature", "lo": -0.5, "hi": 0.5, "n": 11},
        {"kind": "speed", "lo": 0, "hi": 1, "n": 3},
    ]
    core = SpaceCore("any", {"space": table})
    header = VoteHeader(source="b", seq=1, stamp_ns=T0, pose=ORIGIN)
    votes = np.zeros(core.space.shape)
    votes[8, 2] = 1.0  # the preferred option ...
    veto = np.zeros(core.space.shape, dtype=bool)
    veto[8, 2] = True  # ... forbidden
    msg = Votes(header=header, axes=core.axes, votes=pack_f32(votes.ravel()), veto=pack_mask(veto))
    core.store.offer("votes/any/b", msg, T0)
    d = core.decide(T0, ORIGIN)
    cmd = d.commands["any"]
    assert isinstance(cmd, Command)
    assert tuple(d.reports[0].chosen_index) != (8, 2)
    every = Votes(header=header, axes=core.axes, votes=msg.votes, veto=pack_mask(np.ones(33, bool)))
    core.store.offer("votes/any/b", msgspec_replace(every, seq=2), T0)
    d = core.decide(T0, ORIGIN)
    assert d.commands == {}
    assert d.reports[0].status == "all_vetoed"
    joint = JointCore("drive", {"curvature_bins": 11, "speed_bins": 3})
    g = GridVotes(
        header=header,
        x=joint.axes[0],
        y=joint.axes[1],
        votes=pack_f32(np.zeros(33)),
        veto=pack_mask(np.ones(33, bool)),
    )
    joint.store.offer("votes/drive/b", g, T0)
    stop = joint.decide(T0, ORIGIN).commands["drive"]
    assert isinstance(stop, DriveCommand)
    assert (stop.curvature, stop.speed) == (0.0, 0.0)


def msgspec_replace(msg: Votes, *, seq: int) -> Votes:
    import msgspec

    return msgspec.structs.replace(msg, header=msgspec.structs.replace(msg.header, seq=seq))
