"""The vote store's receipt and validity rules, against straightforward references.

The store takes a batch in two halves (``absorb`` as samples arrive, ``settle`` at the
cycle), keeps what the rules read from each vote's header, classifies all kept votes in
one pass and keeps the votes as rows of one matrix: each is checked here against the
plain computation it replaces, on random input.
"""

from __future__ import annotations

import math
import random
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from damn.arbiters.store import _AGE_REASONS, _PEEK, Kept, Rules, VoteStore
from damn.behavior import space_spec
from damn.clock import NS
from damn.messages import Codec, Pose2D, SpaceSpec, TurnVotes, VoteHeader, pack_f32
from damn.spaces import curvature_space

FAST = settings(max_examples=60, deadline=None)
T0 = 1_800_000_000 * NS
K = 11
SPACE = curvature_space(K, 0.125)
SPEC = space_spec(SPACE)
CODEC: Codec[TurnVotes] = Codec(TurnVotes)
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def vote(
    name: str,
    *,
    seq: int = 1,
    stamp: int = T0,
    instance: str = "",
    ttl: float = 1.0,
    pose: Pose2D = ORIGIN,
    spec: SpaceSpec = SPEC,
    level: float = 0.0,
) -> TurnVotes:
    return TurnVotes(
        header=VoteHeader(
            source=name, seq=seq, stamp_ns=stamp, pose=pose, ttl_s=ttl, instance=instance
        ),
        space=spec,
        votes=pack_f32(np.linspace(-1.0, 1.0, spec.n) * 0.5 + level * 0.5),
    )


def make_store(**kw: Any) -> VoteStore[TurnVotes]:
    return VoteStore("turn", TurnVotes, space_check=lambda m: m.space == SPEC, **kw)


def reference_ingest(store: VoteStore[Any], samples: list[tuple[str, bytes]], now: int) -> None:
    """The batch rule as first written: group by (key, process), re-inserting a group at
    each arrival, sort each newest first and try until one is kept or refused for its
    age or process."""
    groups: dict[tuple[str, str], list[tuple[int, int, int, bytes]]] = {}
    for order, (key, data) in enumerate(samples, start=1):
        try:
            h = _PEEK.decode(data).header
        except Exception:
            store.received += 1
            store._decode(key, data)
            continue
        group = groups.pop((key, h.instance), None) or []
        group.append((h.stamp_ns, h.seq, order, data))
        groups[(key, h.instance)] = group
    for (key, _), group in groups.items():
        group.sort(reverse=True)
        for i, (*_, data) in enumerate(group):
            store.received += 1
            msg = store._decode(key, data)
            if msg is None:
                continue
            reason = store._offer(key, msg, now)
            if reason is None or reason in _AGE_REASONS:
                rest = len(group) - i - 1
                store.received += rest
                store.superseded += rest
                break


def state(store: VoteStore[Any]) -> tuple[Any, ...]:
    return (
        {n: (k.msg, k.received_ns) for n, k in store.kept.items()},
        {n: {i: k.msg for i, k in c.items()} for n, c in store.candidates.items()},
        {n: set(r) for n, r in store.retired.items()},
        store.counters(),
        dict(store.departed),
    )


@st.composite
def batches(draw: st.DrawFn) -> list[list[tuple[str, bytes]]]:
    """A few cycles of samples: several behaviors and processes, stamps in any arrival
    order (equal ones too), some payloads bad or misnamed, a restarted sender."""
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    names = ["a", "b", "c"]
    out = []
    for cycle in range(draw(st.integers(1, 4))):
        samples: list[tuple[str, bytes]] = []
        for _ in range(draw(st.integers(0, 25))):
            name = rng.choice(names)
            key = f"damn/x/votes/turn/{name}"
            kind = rng.random()
            if kind < 0.06:
                samples.append((key, b"\x92\x01"))  # not a vote at all
                continue
            src = rng.choice(names) if kind < 0.12 else name  # misnamed sometimes
            stamp = T0 + cycle * NS // 10 + rng.choice([0, 1, 2, 5, 9]) * 1000
            if kind > 0.97:
                stamp -= 3 * NS  # a restarted sender (its clock went back)
            msg = vote(
                src,
                seq=rng.randint(0, 3),
                stamp=stamp,
                instance=rng.choice(["", "", "", "p:2"]),
                level=rng.uniform(-1, 1),
            )
            if 0.12 <= kind < 0.16:  # a vote out of range: refused by the codec's check
                msg = TurnVotes(header=msg.header, space=msg.space, votes=pack_f32([2.0] * K))
            samples.append((key, CODEC.encode(msg)))
        out.append(samples)
    return out


@FAST
@given(cycles=batches(), split=st.integers(0, 30), forget=st.booleans())
def test_absorb_and_settle_decide_as_the_batch_rule_did(
    cycles: list[list[tuple[str, bytes]]], split: int, forget: bool
) -> None:
    ref, new, halves = make_store(), make_store(), make_store()
    for c, samples in enumerate(cycles):
        now = T0 + c * NS // 10 + NS // 20
        if forget and c == 1:
            for s in (ref, new, halves):
                s.forget("b", now - 1)
        reference_ingest(ref, samples, now)
        new.ingest(samples, now)
        halves.absorb(samples[:split])  # as samples arrive, between cycles
        halves.absorb(iter(samples[split:]))
        halves.settle(now)
        assert state(new) == state(ref)
        assert state(halves) == state(ref)
        for s in (ref, new, halves):
            s.classify(now, ORIGIN)  # hands names over, as a cycle does
        assert state(new) == state(ref) == state(halves)


def test_settle_without_absorb_and_an_empty_batch_change_nothing() -> None:
    store = make_store()
    store.settle(T0)
    store.ingest([], T0)
    assert store.counters()["received"] == 0
    assert not store.kept


def test_kept_takes_the_header_once_and_again_when_the_vote_changes() -> None:
    k = Kept(vote("a", seq=4, stamp=T0 + 7, instance="h:1", ttl=0.5), T0)
    assert (k.source, k.seq, k.stamp_ns, k.instance, k.ttl_ns) == ("a", 4, T0 + 7, "h:1", 0.5 * NS)
    assert k.space_ok is None
    k.space_ok = True
    k.msg = vote("a", seq=5, stamp=T0 + 9, ttl=2.0)
    assert (k.seq, k.stamp_ns, k.instance, k.ttl_ns, k.space_ok) == (5, T0 + 9, "", 2 * NS, None)
    assert k == Kept(vote("a", seq=5, stamp=T0 + 9, ttl=2.0), T0)
    assert k != Kept(vote("a", seq=5, stamp=T0 + 9, ttl=2.0), T0 + 1)


@FAST
@given(seed=st.integers(0, 2**32 - 1), pose_sensitive=st.booleans(), with_pose=st.booleans())
def test_classify_gives_each_vote_the_status_that_status_gives(
    seed: int, pose_sensitive: bool, with_pose: bool
) -> None:
    rng = random.Random(seed)
    weights = {n: rng.choice([0.0, 0.5, 2.0]) for n in "abcdefg" if rng.random() < 0.7}
    store = make_store(
        weights=weights,
        default_weight=rng.choice([None, 0.0, 1.0]),
        rules=Rules(
            future_tolerance_s=0.1,
            max_pose_distance_m=2.0,
            max_pose_heading_rad=0.5,
            pose_sensitive=pose_sensitive,
        ),
    )
    now = T0 + NS
    for name in "abcdefghij":
        pose = Pose2D(
            x=rng.uniform(-3, 3),
            y=rng.uniform(-3, 3),
            theta=rng.uniform(-4, 4),
            frame=rng.choice(["odom", "odom", "map"]),
        )
        msg = vote(
            name,
            stamp=now + rng.choice([-3 * NS, -NS // 2, 0, NS // 20, NS // 5]),
            ttl=rng.choice([0.2, 1.0, 5.0]),
            pose=pose,
            spec=SPEC if rng.random() < 0.8 else space_spec(curvature_space(K + 2, 0.125)),
        )
        store.kept[name] = Kept(msg, now)
    pose = Pose2D(x=0.5, y=-0.2, theta=3.0) if with_pose else None
    expected = [(n, store.status(store.kept[n], now, pose)) for n in sorted(store.kept)]
    before = Counter(store.statuses)
    got = store.classify(now, pose)
    assert [(n, st) for n, _, st in got] == expected
    assert all(k is store.kept[n] for n, k, _ in got)
    assert store.statuses - before == Counter(st for _, st in expected)


def test_the_space_check_is_asked_once_per_vote() -> None:
    asked: list[str] = []

    def check(m: TurnVotes) -> bool:
        asked.append(m.header.source)
        return bool(m.space == SPEC)

    store = VoteStore("turn", TurnVotes, space_check=check)
    store.offer("v/a", vote("a"), T0)
    store.offer("v/b", vote("b", spec=space_spec(curvature_space(K + 2, 0.125))), T0)
    for _ in range(3):
        assert [st for _, _, st in store.classify(T0, None)] == ["valid", "space"]
    assert sorted(asked) == ["a", "b"]
    store.offer("v/a", vote("a", seq=2), T0)  # a new vote: asked again
    store.classify(T0, None)
    assert sorted(asked) == ["a", "a", "b"]


def test_the_matrix_holds_the_kept_votes_converted_once() -> None:
    store = make_store(rows=K)
    names = [f"b{i:02d}" for i in range(20)]  # more than the first allocation: it grows
    for i, n in enumerate(names):
        store.offer(f"v/{n}", vote(n, level=i / 20), T0)

    def expected(ns: list[str]) -> np.ndarray:
        return np.stack([store.kept[n].msg.array() for n in ns])

    kepts = [store.kept[n] for n in names]
    m = store.matrix(kepts)
    np.testing.assert_array_equal(m, expected(names))
    assert m.dtype == np.float64
    assert m.shape == (20, K)
    order = names[::-3]
    np.testing.assert_array_equal(store.matrix([store.kept[n] for n in order]), expected(order))
    # a new vote replaces its row at the next use; a forgotten name frees its row
    store.offer("v/b03", vote("b03", seq=2, level=-1.0), T0)
    store.forget("b05", T0)
    rest = [n for n in names if n != "b05"]
    np.testing.assert_array_equal(store.matrix([store.kept[n] for n in rest]), expected(rest))
    store.offer("v/new", vote("new", seq=1, level=0.7), T0 + 1)
    both = ["new", "b00", "b19"]
    np.testing.assert_array_equal(store.matrix([store.kept[n] for n in both]), expected(both))
    assert store.matrix([]).shape == (0, K)
    with pytest.raises(ValueError, match="rows"):
        make_store().matrix(kepts)
    with pytest.raises(ValueError, match="rows"):
        make_store().keep_rows(0)


def test_a_handed_over_vote_gets_its_row() -> None:
    store = make_store(rows=K)
    store.offer("v/a", vote("a", instance="old", level=-0.5), T0)
    np.testing.assert_array_equal(
        store.matrix([store.kept["a"]]), store.kept["a"].msg.array()[None, :]
    )
    store.offer("v/a", vote("a", instance="new", level=0.5, stamp=T0 + 1), T0 + 1)
    store.classify(T0 + 2, None)  # valid at once: it takes the name over
    assert store.kept["a"].instance == "new"
    row = store.matrix([store.kept["a"]])
    np.testing.assert_array_equal(row, store.kept["a"].msg.array()[None, :])
    assert not math.isclose(float(row[0, 0]), -0.75)
