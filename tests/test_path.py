"""The path arbiter core: hand-computed cases, invariance, uncertainty and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damn.arbiters.path import PathConfig, PathCore
from damn.clock import NS
from damn.messages import (
    DriveCommand,
    Pose2D,
    UtilityVotes,
    VehicleState,
    VoteHeader,
    encode,
    pack_f32,
    unpack_f32,
)

KEY = "damn/t/votes/path/"
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def vote(
    name: str,
    xs: list[float],
    ys: list[float],
    us: list[float],
    *,
    sigma: float = 0.0,
    radius: float = 1.0,
    kind: str = "event",
    stamp_ns: int = 0,
    ttl_s: float = 100.0,
) -> UtilityVotes:
    return UtilityVotes(
        header=VoteHeader(source=name, seq=1, stamp_ns=stamp_ns, pose=ORIGIN, ttl_s=ttl_s),
        x=pack_f32(xs),
        y=pack_f32(ys),
        utility=pack_f32(us),
        sigma=pack_f32([sigma] * len(xs)),
        radius=radius,
        kind=kind,  # type: ignore[arg-type]
    )


def core(**config: object) -> PathCore:
    return PathCore("path", {"speed_mps": 5.0, "horizon_s": 5.0, **config})


def curvature(c: PathCore, pose: Pose2D, now_ns: int = 0) -> float:
    cmd = c.decide(now_ns, pose).commands["path"]
    assert isinstance(cmd, DriveCommand)
    return cmd.curvature


def test_one_goal_element_gives_the_arc_through_it() -> None:
    """At (20, 5) from the origin heading +x: curvature 2y / (x^2 + y^2) = 0.023529."""
    c = core()
    c.store.offer(KEY + "goal", vote("goal", [20.0], [5.0], [1.0]), 0)
    assert curvature(c, ORIGIN) == pytest.approx(2 * 5 / (20**2 + 5**2), abs=1e-3)


def test_an_old_vote_is_re_expressed_for_the_new_state() -> None:
    """Voted once and never re-sent; the vehicle since moved to (5, 0): 2*5/(15^2+5^2)."""
    c = core()
    c.store.offer(KEY + "goal", vote("goal", [20.0], [5.0], [1.0]), 0)
    curvature(c, ORIGIN)
    assert curvature(c, Pose2D(x=5.0, y=0.0, theta=0.0), NS) == pytest.approx(0.04, abs=1e-3)


def test_the_decision_is_the_same_in_any_world_frame() -> None:
    a = core()
    a.store.offer(KEY + "goal", vote("goal", [18.0], [-4.0], [1.0]), 0)
    ka = curvature(a, ORIGIN)
    th, ox, oy = 2.3, -40.0, 17.0

    def move(x: float, y: float) -> tuple[float, float]:
        return ox + math.cos(th) * x - math.sin(th) * y, oy + math.sin(th) * x + math.cos(th) * y

    b = core()
    gx, gy = move(18.0, -4.0)
    b.store.offer(KEY + "goal", vote("goal", [gx], [gy], [1.0]), 0)
    assert curvature(b, Pose2D(x=ox, y=oy, theta=th)) == pytest.approx(ka, abs=1e-6)


def test_an_obstacle_on_an_arc_lowers_that_arc_and_uncertainty_widens_it() -> None:
    def eus(sigma0: float, per_m: float, obstacle: bool = True) -> np.ndarray:
        c = core(sigma0_m=sigma0, sigma_per_m=per_m, swerve=False)
        xs, ys, us = [30.0, 12.0], [0.0, 0.0], [1.0, -1.0]
        n = 2 if obstacle else 1
        # One behavior with both elements, so the weights stay the same.
        c.store.offer(KEY + "w", vote("w", xs[:n], ys[:n], us[:n], radius=0.5), 0)
        c.decide(0, ORIGIN)
        assert c.last_eu is not None
        return c.last_eu[:51]

    straight = 25  # the middle of 51 arcs: curvature 0, through the obstacle
    for sigma0, per_m in [(0.0, 0.0), (0.2, 0.05)]:
        lowered = eus(sigma0, per_m, obstacle=False) - eus(sigma0, per_m)
        assert lowered[straight] > 0.2  # the arc through it loses most (0.28 when unsure)
        assert lowered.max() == pytest.approx(lowered[straight])
        assert (lowered >= -1e-12).all()  # a negative element never raises a candidate
    # More position uncertainty avoids a wider region: more arcs are lowered.
    certain = eus(0.0, 0.0, obstacle=False) - eus(0.0, 0.0)
    unsure = eus(0.2, 0.05, obstacle=False) - eus(0.2, 0.05)
    assert (unsure > 0.01).sum() > (certain > 0.01).sum()


def test_latency_is_accounted_for_with_the_commands_in_flight() -> None:
    """With 1 s of latency, the arbiter knows the vehicle still follows what it sent a
    moment ago, so its command differs from the one without latency."""
    goal = vote("goal", [20.0], [5.0], [1.0])
    now = core(latency_s=0.0)
    now.store.offer(KEY + "goal", goal, 0)
    late = core(latency_s=1.0)
    late.store.offer(KEY + "goal", goal, 0)
    late._remember(-NS // 2, -0.1)  # a hard right turn still in flight
    k0, k1 = curvature(now, ORIGIN), curvature(late, ORIGIN)
    assert k1 > k0 + 0.005  # it turns harder left, to make up for the right turn to come


def test_ties_go_to_the_current_curvature() -> None:
    c = core(swerve=False)
    c.store.offer(KEY + "far", vote("far", [500.0], [0.0], [1.0], radius=0.5), 0)  # out of reach
    c.observe(VehicleState(stamp_ns=0, pose=ORIGIN, speed=5.0, curvature=0.05))
    assert curvature(c, ORIGIN) == pytest.approx(0.05)


def test_road_elements_pull_the_vehicle_back_onto_the_road() -> None:
    c = core()
    xs = list(np.arange(0.0, 40.0, 1.0))
    c.store.offer(KEY + "road", vote("road", xs, [0.0] * len(xs), [1.0] * len(xs), kind="path"), 0)
    assert curvature(c, Pose2D(x=0.0, y=2.0, theta=0.0)) < -0.005  # 2 m left: turn right
    assert curvature(c, Pose2D(x=0.0, y=-2.0, theta=0.0)) > 0.005


def test_the_report_has_the_candidates_and_contributions() -> None:
    c = core(weights={"goal": 1.0, "obst": 3.0})
    c.store.offer(KEY + "goal", vote("goal", [20.0], [0.0], [1.0]), 0)
    c.store.offer(KEY + "obst", vote("obst", [10.0], [2.0], [-1.0]), 0)
    (rep,) = c.decide(0, ORIGIN).reports
    assert rep.status == "ok"
    assert rep.space is not None
    assert rep.space.n == 51
    assert len(unpack_f32(rep.weighted)) == 51
    lines = {b.name: b for b in rep.behaviors}
    assert lines["goal"].contribution is not None
    assert lines["goal"].contribution > 0
    assert lines["obst"].contribution is not None
    assert lines["obst"].contribution <= 0
    total = sum(b.contribution or 0.0 for b in rep.behaviors)
    assert total == pytest.approx(rep.decision["eu"], abs=1e-9)


@pytest.mark.parametrize(
    ("field", "bad", "reason"),
    [
        ("x", pack_f32([math.nan]), "nonfinite"),
        ("utility", pack_f32([1.5]), "range"),
        ("sigma", pack_f32([-1.0]), "range"),
    ],
)
def test_bad_elements_are_refused_and_never_move_the_vehicle(
    field: str, bad: bytes, reason: str
) -> None:
    import msgspec

    c = core()
    msg = msgspec.structs.replace(vote("bad", [10.0], [0.0], [1.0]), **{field: bad})
    c.store.ingest([(KEY + "bad", encode(msg))], 0)
    assert c.store.refused[reason] == 1
    assert not c.store.kept
    assert c.decide(0, ORIGIN).commands == {}  # no vote: no command (the bridge stops)


def test_a_million_elements_and_a_far_future_stamp_are_refused() -> None:
    c = core()
    n = 1_000_000
    big = vote("big", [0.0] * n, [0.0] * n, [0.5] * n)
    c.store.ingest([(KEY + "big", encode(big))], 0)
    assert c.store.refused["length"] == 1
    c.store.offer(KEY + "future", vote("future", [20.0], [0.0], [1.0], stamp_ns=3600 * NS), 0)
    d = c.decide(0, ORIGIN)
    assert d.commands == {}
    assert {b.name: b.status for b in d.reports[0].behaviors} == {"future": "future"}


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match=r"speed_mps\s+Input should be greater than 0"):
        PathConfig(speed_mps=0)
    with pytest.raises(ValueError, match=r"latency_s\s+Input should be a finite number"):
        PathConfig(latency_s=math.nan)


def test_under_latency_the_path_arbiter_stays_on_the_road_where_pursuit_oscillates() -> None:
    """The paper's claim, as benchmarks/latency.py measures it (docs/navigation.md):
    5 m/s, 2 m off the road, 1.5 s of command latency."""
    from benchmarks.latency import run_one

    turn = run_one("turn", 1.5, duration_s=25.0)
    path = run_one("path", 1.5, duration_s=25.0)
    assert not path["left_road"]
    assert path["overshoot_m"] < 0.5
    assert path["rms_last10_m"] < 0.1
    assert turn["left_road"]
    assert turn["rms_last10_m"] > 10 * path["rms_last10_m"]
    calm = run_one("turn", 0.0, duration_s=25.0)
    # without latency both settle
    assert not calm["left_road"]
    assert calm["rms_last10_m"] < 0.1


def test_the_pre_blurred_field_matches_the_exact_sum() -> None:
    """A path vote's field, looked up, against the closed form summed over its elements."""
    from damn.arbiters.path import UtilityField

    rng = np.random.default_rng(5)
    n = 200
    xs, ys = rng.uniform(0, 20, n), rng.uniform(-5, 5, n)
    us = rng.uniform(-1, 1, n)
    v = vote("road", list(xs), list(ys), list(us), sigma=0.1, radius=0.5, kind="path")
    levels = np.array([0.0, 0.3, 0.6])
    f = UtilityField(v, levels, reach_sigmas=4.0)
    pts = np.column_stack([rng.uniform(0, 20, 500), rng.uniform(-5, 5, 500)])
    for sigma in (0.0, 0.3, 0.45, 0.6):
        s2 = 0.5**2 + 0.1**2
        var = s2 + sigma**2
        d2 = (pts[:, None, 0] - xs[None, :]) ** 2 + (pts[:, None, 1] - ys[None, :]) ** 2
        exact = (us[None, :] * s2 / var * np.exp(-d2 / (2 * var))).sum(axis=1)
        got = f.sample(pts, np.full(len(pts), sigma))
        # Bilinear on a grid of a quarter of the spread, and linear between levels.
        tol = 0.02 if sigma in (0.0, 0.3, 0.6) else 0.05
        assert np.abs(got - exact).max() <= tol * np.abs(exact).max()
    assert f.sample(np.array([[500.0, 500.0]]), np.zeros(1))[0] == 0.0  # off the grid
