"""Any command space: the kind registry, n-D spaces, n-D fusion (checked against a
brute-force computation written here), the generic core and behavior, and replaying a
core from what its reports name."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from damn.arbiters.space import SpaceCore
from damn.behavior import Behavior, Inputs
from damn.fusion import NoValidVotes, fuse, fuse_nd
from damn.kinds import check_kind_name, kind_info, known_kinds, register_kind
from damn.messages import (
    ANY_CODEC,
    Command,
    Pose2D,
    SpaceSpec,
    VoteHeader,
    Votes,
    encode,
    pack_f32,
)
from damn.spaces import CommandSpace, Space, curvature_space, grid_space, speed_space

NS = 1_000_000_000
T0 = 1_800_000_000 * NS
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)

register_kind("test.opening", unit="m", doc="a gripper's opening (tests)")
register_kind("test.roll", unit="rad", doc="a roll angle (tests)")


# --------------------------------------------------------------------------- kinds


def test_a_registered_kind_builds_spaces_and_an_unknown_one_names_the_known() -> None:
    assert {"curvature", "speed", "pan", "tilt", "test.opening"} <= known_kinds()
    assert kind_info("test.opening").unit == "m"
    CommandSpace("test.opening", 0.0, 0.08, 9)
    with pytest.raises(ValueError, match=r"unknown command space kind 'gripper'.*test\.opening"):
        CommandSpace("gripper", 0.0, 0.08, 9)


def test_registering_again_is_a_no_op_and_another_unit_is_refused() -> None:
    assert register_kind("test.opening", unit="m") is kind_info("test.opening")
    with pytest.raises(ValueError, match="registered already with unit 'm', not 'mm'"):
        register_kind("test.opening", unit="mm")


@pytest.mark.parametrize("bad", ["", "Heading", "9lives", "a b", "x" * 65, "héading"])
def test_kind_names_are_checked(bad: str) -> None:
    with pytest.raises(ValueError, match="is not a name"):
        check_kind_name(bad)
    with pytest.raises(ValueError, match="is not a name"):
        register_kind(bad)


def test_the_wire_takes_any_kind_name_the_receiver_has_never_heard_of() -> None:
    """A recorder without the plugin still decodes its votes (and refuses a bad name)."""
    axes = [SpaceSpec(kind="never.registered", lo=0.0, hi=1.0, n=2)]
    header = VoteHeader(source="x", seq=1, stamp_ns=T0, pose=ORIGIN)
    msg = Votes(header=header, axes=axes, votes=pack_f32([0.5, -0.5]))
    assert ANY_CODEC.decode(encode(msg)) == msg
    bad = Votes(header=header, axes=[SpaceSpec(kind="Bad", lo=0, hi=1, n=2)], votes=msg.votes)
    with pytest.raises(ValueError, match="schema"):
        ANY_CODEC.decode(encode(bad))


# --------------------------------------------------------------------------- spaces


def test_space_of_tables_and_its_shape() -> None:
    s = Space.of(
        [
            {"kind": "test.opening", "lo": 0.0, "hi": 0.08, "n": 5},
            {"kind": "speed", "lo": 0.0, "hi": 1.0, "n": 3},
        ]
    )
    assert s.shape == (5, 3)
    assert s.n == 15
    assert s.kinds == ("test.opening", "speed")
    opening, speed = s.mesh
    assert opening.shape == speed.shape == (5, 3)
    assert opening[4, 0] == 0.08
    assert speed[0, 2] == 1.0
    assert s.value_at(2.0, 1.0) == (0.04, 0.5)
    assert s.nearest_index(0.041, 0.9) == (2, 2)
    assert s.contains_value(0.08, 0.0)
    assert not s.contains_value(0.09, 0.0)
    assert Space.of(grid_space()).shape == (51, 21)
    assert Space.of(curvature_space()).shape == (51,)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ([], "1 to 4 axes"),
        ([speed_space(), speed_space()], "'speed' is on two axes"),
        ([{"kind": "speed", "lo": 0, "hi": 1}], r"needs exactly kind, lo, hi and n"),
        ([{"kind": "speed", "lo": 0, "hi": 1, "n": 3, "step": 1}], "needs exactly"),
        ([{"kind": "nope", "lo": 0, "hi": 1, "n": 3}], "unknown command space kind 'nope'"),
        ([{"kind": "speed", "lo": 1, "hi": 0, "n": 3}], "lo must be smaller than hi"),
        ("speed", "not a command space"),
    ],
)
def test_a_bad_space_is_refused_naming_why(value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Space.of(value)


# --------------------------------------------------------------------------- fuse_nd


def _kernel(sigma: float) -> np.ndarray:
    r = math.floor(4 * sigma)
    x = np.arange(-r, r + 1, dtype=float)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _brute_smooth(a: np.ndarray, sigmas: tuple[float, ...]) -> np.ndarray:
    """Separable smoothing, one output at a time, edges clamped ("nearest")."""
    out = a.copy()
    for axis, s in enumerate(sigmas):
        if s == 0:
            continue
        k = _kernel(s)
        r = (k.size - 1) // 2
        src = out.copy()
        n = a.shape[axis]
        for idx in itertools.product(*(range(m) for m in a.shape)):
            total = 0.0
            for t in range(-r, r + 1):
                j = min(max(idx[axis] + t, 0), n - 1)
                total += k[t + r] * src[(*idx[:axis], j, *idx[axis + 1 :])]
            out[idx] = total
    return out


def _brute_fuse(space: Space, votes: np.ndarray, w: np.ndarray, sigmas: tuple[float, ...]):
    """The paper's pipeline written out: normalized weighted sum, smoothing, the maximum
    (ties: nearest the center), a parabola per axis, the command by linear interpolation."""
    keep = w > 0
    wn = w[keep] / w[keep].sum()
    weighted = np.tensordot(wn, votes[keep], axes=1)
    smoothed = _brute_smooth(weighted, sigmas)
    best = max(
        itertools.product(*(range(m) for m in space.shape)),
        key=lambda i: (
            smoothed[i],
            -sum((2 * i[k] - (space.shape[k] - 1)) ** 2 for k in range(len(i))),
        ),
    )
    command = []
    for k, axis in enumerate(space.axes):
        i, n = best[k], space.shape[k]
        f = float(i)
        if 0 < i < n - 1:
            a = smoothed[(*best[:k], i - 1, *best[k + 1 :])]
            b = smoothed[best]
            c = smoothed[(*best[:k], i + 1, *best[k + 1 :])]
            if a - 2 * b + c != 0:
                f += min(max(0.5 * (a - c) / (a - 2 * b + c), -0.5), 0.5)
        command.append(axis.lo + (axis.hi - axis.lo) * f / (n - 1))
    return weighted, smoothed, best, command


SPACE3 = Space(
    (curvature_space(7, 0.2), speed_space(5, 2.0), CommandSpace("test.opening", 0.0, 0.08, 4))
)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 5),
    sigmas=st.sampled_from([(1.0, 1.0, 1.0), (0.0, 0.7, 1.3), (0.5, 0.0, 0.0)]),
)
def test_fuse_nd_is_the_pipeline_written_out(seed: int, n: int, sigmas: tuple) -> None:
    rng = np.random.default_rng(seed)
    votes = rng.uniform(-1, 1, (n, *SPACE3.shape))
    w = rng.uniform(0, 2, n)
    w[0] = max(w[0], 0.1)
    got = fuse_nd(SPACE3, votes, w, sigma_bins=sigmas)
    weighted, smoothed, best, command = _brute_fuse(SPACE3, votes, w, sigmas)
    np.testing.assert_allclose(got.weighted, weighted, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.smoothed, smoothed, rtol=0, atol=1e-12)
    assert got.peak_index == best
    np.testing.assert_allclose(got.command, command, rtol=0, atol=1e-9)
    assert got.score == pytest.approx(smoothed[best], abs=1e-12)


def test_fuse_nd_properties() -> None:
    rng = np.random.default_rng(7)
    votes = rng.uniform(-1, 1, (3, *SPACE3.shape))
    w = np.array([0.5, 1.0, 2.0])
    base = fuse_nd(SPACE3, votes, w)
    # a weight-0 behavior changes nothing, whatever it votes
    extra = np.concatenate([votes, rng.uniform(-1, 1, (1, *SPACE3.shape))])
    assert fuse_nd(SPACE3, extra, [*w, 0.0]).command == base.command
    # behavior order changes nothing
    order = [2, 0, 1]
    np.testing.assert_allclose(fuse_nd(SPACE3, votes[order], w[order]).command, base.command)
    # mirrored along the symmetric curvature axis: a mirrored command
    mirror = fuse_nd(SPACE3, votes[:, ::-1], w)
    assert mirror.command[0] == pytest.approx(-base.command[0], abs=1e-12)
    assert mirror.command[1:] == pytest.approx(base.command[1:], abs=1e-12)
    # flattened votes are the same votes
    flat = fuse_nd(SPACE3, votes.reshape(3, -1), w)
    assert flat.command == base.command
    with pytest.raises(NoValidVotes):
        fuse_nd(SPACE3, votes, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"does not match the 7x5x4 space"):
        fuse_nd(SPACE3, votes[:, :6], w)
    with pytest.raises(ValueError, match="one per axis"):
        fuse_nd(SPACE3, votes, w, sigma_bins=(1.0, 1.0))


def test_one_axis_is_the_1d_fusion_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    space = curvature_space()
    for _ in range(50):
        votes, w = rng.uniform(-1, 1, (4, 51)), rng.uniform(0.1, 1, 4)
        a, b = fuse(space, votes, w), fuse_nd(Space.of(space), votes, w)
        assert (a.command,) == b.command
        assert (a.peak_index,) == b.peak_index
        assert a.weighted.tobytes() == b.weighted.tobytes()


# --------------------------------------------------------------------------- core, behavior


TABLE = [
    {"kind": "test.opening", "lo": 0.0, "hi": 0.08, "n": 9},
    {"kind": "test.roll", "lo": -1.0, "hi": 1.0, "n": 11},
]


class Grip(Behavior):
    """Prefers one opening and roll (a behavior over a space damn does not know)."""

    default_arbiter = "gripper"

    def __init__(self, name: str, *, opening: float, roll: float, **kw: object) -> None:
        super().__init__(name, **kw)  # type: ignore[arg-type]
        o, r = self.space.mesh
        self.votes = 2 * np.exp(-((o - opening) ** 2) / 2e-4 - (r - roll) ** 2 / 0.5) - 1

    def vote(self, inputs: Inputs) -> np.ndarray:
        return self.votes


def _offer(core: SpaceCore, b: Grip, seq: int = 1) -> None:
    header = VoteHeader(source=b.name, seq=seq, stamp_ns=T0, pose=ORIGIN)
    msg = b.build(header, b.vote(Inputs()))
    assert isinstance(msg, Votes)
    core.store.offer(f"votes/gripper/{b.name}", ANY_CODEC.decode(encode(msg)), T0)


def test_the_core_fuses_a_new_space_and_its_report_rebuilds_it_exactly() -> None:
    core = SpaceCore("gripper", {"space": TABLE, "weights": {"wide": 0.8, "narrow": 0.2}})
    wide = Grip("wide", space=TABLE, opening=0.06, roll=0.2)
    narrow = Grip("narrow", space=TABLE, opening=0.02, roll=0.0)
    for b in (wide, narrow):
        _offer(core, b)
    d = core.decide(T0, ORIGIN)
    cmd = d.commands["gripper"]
    assert isinstance(cmd, Command)
    sent = np.stack([wide.votes, narrow.votes]).astype(np.float32)  # as on the wire
    expected = fuse_nd(core.space, sent, [0.8, 0.2])
    assert cmd.values == dict(zip(("test.opening", "test.roll"), expected.command, strict=True))
    assert cmd.values["test.opening"] > 0.04  # the heavier behavior wins
    (rep,) = d.reports
    assert rep.core == "damn.arbiters.space:SpaceCore"
    assert rep.axes == core.axes
    assert rep.chosen_index == list(expected.peak_index)
    # the report's core and config rebuild the core: the same decision, bit for bit
    again = SpaceCore("gripper", rep.config)
    for b in (wide, narrow):
        _offer(again, b)
    d2 = again.decide(T0, ORIGIN)
    assert encode(d2.commands["gripper"]) == encode(cmd)
    assert encode(d2.reports[0]) == encode(rep)


def test_votes_over_other_axes_are_not_counted_and_check_says_why() -> None:
    core = SpaceCore("gripper", {"space": TABLE})
    other = [dict(TABLE[0]), dict(TABLE[1], n=13)]
    _offer(core, Grip("odd", space=other, opening=0.0, roll=0.0))
    d = core.decide(T0, ORIGIN)
    assert d.commands == {}
    assert d.reports[0].status == "no_valid_votes"
    assert [b.status for b in d.reports[0].behaviors] == ["space"]
    why = core.accepts(Space.of(other))
    assert why is not None
    assert "not arbiter 'gripper'" in why
    assert core.accepts(Space.of(TABLE)) is None


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"space": []}, "space"),
        ({"space": [{"kind": "nope", "lo": 0, "hi": 1, "n": 3}]}, "unknown command space kind"),
        ({"space": TABLE, "smoothing_sigma_bins": [1.0]}, "1 widths for 2 axes"),
        ({"space": TABLE, "colour": "red"}, "colour"),
    ],
)
def test_a_bad_core_configuration_is_refused(config: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SpaceCore("gripper", config)


def test_the_behavior_clips_and_refuses_a_wrong_shape() -> None:
    b = Grip("wide", space=TABLE, opening=0.06, roll=0.2)
    header = VoteHeader(source="wide", seq=1, stamp_ns=T0, pose=ORIGIN)
    msg = b.build(header, np.full(b.space.shape, 3.0))
    assert isinstance(msg, Votes)
    assert set(msg.array().ravel()) == {1.0}
    assert b.votes_clipped == b.space.n
    with pytest.raises(ValueError, match=r"shape \(9,\), the space has shape \(9, 11\)"):
        b.build(header, np.zeros(9))
    assert b.wiring().publishes[0].type is Votes
