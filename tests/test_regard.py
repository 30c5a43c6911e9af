"""The field-of-regard arbiter core and its geometry: hand-computed cases and bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from damn.arbiters.regard import RegardConfig, RegardCore
from damn.camera import HeadModel, fill_polygon
from damn.clock import NS
from damn.messages import (
    PanTiltCommand,
    Pose2D,
    Region,
    RegionVotes,
    VoteHeader,
    encode,
    pack_f32,
    unpack_f32,
)

KEY = "damn/t/votes/regard/"
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def square(cx: float, cy: float, h: float = 1.0) -> list[tuple[float, float]]:
    return [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h)]


def vote(
    name: str,
    regions: list[tuple[list[tuple[float, float]], float]],
    *,
    seq: int = 1,
    stamp_ns: int = 0,
    ttl_s: float = 5.0,
) -> RegionVotes:
    return RegionVotes(
        header=VoteHeader(source=name, seq=seq, stamp_ns=stamp_ns, pose=ORIGIN, ttl_s=ttl_s),
        regions=[
            Region(points=pack_f32(np.asarray(p, dtype=np.float64).ravel()), value=v)
            for p, v in regions
        ],
    )


def core(**config: object) -> RegardCore:
    return RegardCore("regard", {"height_m": 2.0, **config})


def command(c: RegardCore, now_ns: int, pose: Pose2D) -> PanTiltCommand:
    cmd = c.decide(now_ns, pose).commands["regard"]
    assert isinstance(cmd, PanTiltCommand)
    return cmd


# --------------------------------------------------------------------------- geometry


def test_footprint_corners_by_hand() -> None:
    """2 m up, 60 x 40 degrees, pan 0, 30 degrees down: the issue's corners."""
    m = HeadModel(height=2.0, hfov=math.radians(60), vfov=math.radians(40), range_max=100.0)
    fp = m.footprint(0.0, math.radians(30.0))
    near, far = 2 / math.tan(math.radians(50)), 2 / math.tan(math.radians(10))
    assert near == pytest.approx(1.678, abs=1e-3)
    assert far == pytest.approx(11.343, abs=1e-3)
    expected = [(1.678, -1.416), (11.343, -6.249), (11.343, 6.249), (1.678, 1.416)]
    np.testing.assert_allclose(fp, expected, atol=1e-3)


def test_footprint_clipped_at_range_and_turns_with_pan() -> None:
    m = HeadModel(height=2.0, range_max=8.0)
    fp = m.footprint(0.0, math.radians(30.0), samples=8)
    assert np.hypot(fp[:, 0], fp[:, 1]).max() == pytest.approx(8.0)
    # The sampled outline is a simple polygon through the corners, counter-clockwise.
    fine = HeadModel(height=2.0, range_max=100.0).footprint(0.0, math.radians(30.0), samples=4)
    x, y = fine[:, 0], fine[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    np.testing.assert_allclose(
        fine[::4], [(1.678, -1.416), (11.343, -6.249), (11.343, 6.249), (1.678, 1.416)], atol=1e-3
    )
    left = m.footprint(math.pi / 2, math.radians(30.0))
    np.testing.assert_allclose(left[:, 1], m.footprint(0.0, math.radians(30.0))[:, 0], atol=1e-9)


def test_aim_and_ground_point_are_inverse() -> None:
    m = HeadModel(height=1.5, mount_x=0.4, mount_y=-0.2, range_max=50.0)
    for x, y in [(10.0, 3.0), (-4.0, 7.0), (2.0, -2.0)]:
        pan, tilt = m.aim(x, y)
        assert m.ground_point(pan, tilt) == pytest.approx((x, y))
        u, v, front = m.image_coords([x - 0.4], [y + 0.2], pan, tilt)
        assert front[0]
        assert abs(u[0]) < 1e-9
        assert abs(v[0]) < 1e-9


def test_fill_polygon_cells_by_hand() -> None:
    xs = ys = np.arange(6) + 0.5
    mask = fill_polygon(xs, ys, [(1, 1), (4, 1), (1, 4)])  # a right triangle, x + y <= 5
    # Row y = 1.5: 1 <= x <= 3.5 (a centre on the edge counts): x = 1.5, 2.5, 3.5.
    assert mask[1].tolist() == [False, True, True, True, False, False]
    assert mask[2].tolist() == [False, True, True, False, False, False]  # x <= 2.5
    assert mask[3].tolist() == [False, True, False, False, False, False]  # x <= 1.5
    assert not mask[0].any()
    assert not mask[4].any()
    assert not mask[5].any()


# --------------------------------------------------------------------------- scoring


def test_fft_scores_equal_a_direct_sum_over_cells() -> None:
    """The pan-tilt-space correlation gives the same score as summing the centre-weighted
    votes inside each candidate's image, cell by cell."""
    c = core()
    c.store.offer(KEY + "goal", vote("goal", [(square(10, 10), 1.0), (square(4, -3), -0.5)]), 0)
    c.decide(0, ORIGIN)
    assert c.last_scores is not None
    per = c.last_scores[0]
    cell = c.config.cell_m
    xs = np.arange(-30, 30, cell) + cell / 2
    gx, gy = np.meshgrid(xs, xs)
    value = np.where(fill_polygon(xs, xs, square(10, 10)), 1.0, 0.0)
    value += np.where(fill_polygon(xs, xs, square(4, -3)), -0.5, 0.0)
    h = c.head
    for ip, it in [(43, 2), (43, 4), (30, 5), (25, 8), (34, 1)]:
        pan, tilt = c.grid.x.values[ip], c.grid.y.values[it]
        u, v, front = h.image_coords(gx, gy, pan, tilt)
        q = np.clip(1 - (u / (h.hfov / 2)) ** 2, 0, None) * np.clip(
            1 - (v / (h.vfov / 2)) ** 2, 0, None
        )
        r = np.hypot(gx, gy)
        q = q * front * (r <= h.range_max) * (r >= h.range_min)
        direct = float((q * value).sum() * cell * cell / c.scorer.norm)
        assert per[ip, it] == pytest.approx(direct, rel=0.05, abs=2e-4), (ip, it)


def test_the_camera_points_at_a_single_region() -> None:
    c = core()
    c.store.offer(KEY + "goal", vote("goal", [(square(10, 10), 1.0)]), 0)
    cmd = command(c, 0, ORIGIN)
    assert math.degrees(cmd.pan) == pytest.approx(45.0, abs=1.0)
    assert cmd.tilt == pytest.approx(math.atan2(2.0, math.hypot(10, 10)), abs=math.radians(1.0))
    rep = c.decide(NS, ORIGIN).reports[0]
    assert rep.status == "ok"
    assert [a.kind for a in rep.axes] == ["pan", "tilt"]
    assert rep.decision["target_x"] == pytest.approx(10.0, abs=0.5)
    assert rep.decision["target_y"] == pytest.approx(10.0, abs=0.5)
    line = rep.behaviors[0]
    assert line.contribution is not None
    assert line.contribution > 0
    assert len(unpack_f32(line.votes)) == c.grid.n == len(unpack_f32(rep.weighted))


def test_a_negative_region_lowers_every_candidate_that_covers_it() -> None:
    base = core()
    base.store.offer(KEY + "goal", vote("goal", [(square(12, 0, 4), 0.5)]), 0)
    base.decide(0, ORIGIN)
    with_neg = core()
    with_neg.store.offer(
        KEY + "goal", vote("goal", [(square(12, 0, 4), 0.5), (square(6, 6), -1.0)]), 0
    )
    with_neg.decide(0, ORIGIN)
    assert base.last_scores is not None
    assert with_neg.last_scores is not None
    before, after = base.last_scores[0], with_neg.last_scores[0]
    # Candidates whose image covers the negative region (by the direct test).
    h = base.head
    covers = np.zeros(before.shape, dtype=bool)
    for ip, pan in enumerate(base.grid.x.values):
        for it, tilt in enumerate(base.grid.y.values):
            covers[ip, it] = bool(h.in_view([6.0], [6.0], pan, tilt)[0])
    assert covers.sum() > 10
    assert (after[covers] < before[covers] - 1e-6).all()
    np.testing.assert_allclose(after[~covers], before[~covers], atol=0.02)


def test_scores_do_not_depend_on_the_world_frame() -> None:
    """The same scene moved and turned in the world gives the same command."""
    a = core()
    a.store.offer(KEY + "goal", vote("goal", [(square(8, 4), 1.0)]), 0)
    ca = command(a, 0, ORIGIN)
    b = core()
    th, ox, oy = 1.1, 37.0, -12.0
    moved = [
        (ox + math.cos(th) * x - math.sin(th) * y, oy + math.sin(th) * x + math.cos(th) * y)
        for x, y in square(8, 4)
    ]
    b.store.offer(KEY + "goal", vote("goal", [(moved, 1.0)]), 0)
    cb = command(b, 0, Pose2D(x=ox, y=oy, theta=th))
    # Within the map's raster (world-aligned 0.5 m cells cut the turned square a little
    # differently): well under a degree.
    assert cb.pan == pytest.approx(ca.pan, abs=math.radians(0.5))
    assert cb.tilt == pytest.approx(ca.tilt, abs=math.radians(0.5))


# --------------------------------------------------------------------------- the hold loop


def test_the_head_keeps_pointing_at_a_region_voted_once_until_it_expires() -> None:
    """One vote, never re-sent; the vehicle drives and turns: the pan follows the
    bearing of the world point in the moving vehicle frame, then the default."""
    c = core(default_pan_deg=0.0, default_tilt_deg=20.0)
    target = (15.0, 8.0)
    c.store.offer(KEY + "goal", vote("goal", [(square(*target, 0.5), 1.0)], ttl_s=4.0), 0)
    x = y = th = 0.0
    dt, k, v = 0.1, 0.05, 2.0
    arbitrations = c.arbitrations
    for i in range(int(3.9 / dt)):
        now = round(i * dt * NS)
        pose = Pose2D(x=x, y=y, theta=th)
        cmd = command(c, now, pose)
        bearing = math.atan2(target[1] - y, target[0] - x) - th
        assert cmd.pan == pytest.approx(math.atan2(math.sin(bearing), math.cos(bearing)), abs=0.03)
        rng = math.hypot(target[0] - x, target[1] - y)
        assert cmd.tilt == pytest.approx(math.atan2(2.0, rng), abs=0.03)
        th += v * k * dt
        x += v * math.cos(th) * dt
        y += v * math.sin(th) * dt
    assert c.arbitrations - arbitrations < 0.5 * int(3.9 / dt)  # most cycles only re-aimed
    after = command(c, round(4.5 * NS), Pose2D(x=x, y=y, theta=th))
    assert after.pan == pytest.approx(0.0)
    assert after.tilt == pytest.approx(math.radians(20.0))
    rep = c.decide(round(5.0 * NS), Pose2D(x=x, y=y, theta=th)).reports
    assert rep == [] or rep[0].status == "no_valid_votes"


def test_a_nearly_equal_rival_does_not_steal_the_camera() -> None:
    c = core(switch_margin=0.2, settle_s=0.0)
    c.store.offer(KEY + "a", vote("a", [(square(10, 6), 1.0)]), 0)
    first = command(c, 0, ORIGIN)
    # A second region, mirrored and a little better, appears: not enough to switch.
    c.store.offer(
        KEY + "a", vote("a", [(square(10, 6), 1.0), (square(10, -6, 1.05), 1.0)], seq=2), 0
    )
    again = command(c, NS, ORIGIN)
    assert again.pan == pytest.approx(first.pan, abs=1e-6)
    # A much better one elsewhere: switch.
    c.store.offer(
        KEY + "a", vote("a", [(square(10, 6), 0.3), (square(10, -6, 2.0), 1.0)], seq=3), 0
    )
    moved = command(c, 2 * NS, ORIGIN)
    assert moved.pan < 0


def test_only_negative_votes_give_the_default_direction() -> None:
    c = core(default_pan_deg=10.0, default_tilt_deg=15.0)
    c.store.offer(KEY + "obst", vote("obst", [(square(8, 0, 3), -1.0)]), 0)
    cmd = command(c, 0, ORIGIN)
    assert (math.degrees(cmd.pan), math.degrees(cmd.tilt)) == pytest.approx((10.0, 15.0))


def test_weights_renormalize_over_valid_behaviors() -> None:
    c = core(weights={"left": 1.0, "right": 3.0})
    c.store.offer(KEY + "left", vote("left", [(square(10, 8), 1.0)]), 0)
    c.store.offer(KEY + "right", vote("right", [(square(10, -8), 1.0)], ttl_s=0.5), 0)
    assert command(c, 0, ORIGIN).pan < 0  # the heavier right wins
    later = command(c, NS, ORIGIN)  # right expired: left alone decides
    assert later.pan > 0
    (rep,) = c.decide(2 * NS, ORIGIN).reports
    lines = {b.name: b for b in rep.behaviors}
    assert lines["right"].status == "stale"
    assert lines["right"].contribution is None
    assert lines["left"].contribution == pytest.approx(rep.decision["score"], rel=0.05)


# --------------------------------------------------------------------------- bad input


def _raw(name: str, points: list[float], value: float = 1.0) -> bytes:
    msg = vote(name, [])
    bad = RegionVotes(header=msg.header, regions=[Region(points=pack_f32(points), value=value)])
    return encode(bad)


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        ([0, 0, 5, math.nan, 5, 5], "nonfinite"),
        ([0, 0, 5, 5], "length"),
        ([float(i % 7) for i in range(2_000_000)], "length"),
    ],
)
def test_bad_regions_are_refused_counted_and_never_move_the_head(
    points: list[float], reason: str
) -> None:
    c = core(default_pan_deg=0.0, default_tilt_deg=20.0)
    c.store.ingest([(KEY + "bad", _raw("bad", points))], 0)
    assert c.store.refused[reason] == 1
    assert c.store.kept == {}
    cmd = command(c, 0, ORIGIN)
    assert (cmd.pan, cmd.tilt) == pytest.approx((0.0, math.radians(20.0)))


def test_a_value_out_of_range_is_refused() -> None:
    c = core()
    c.store.ingest([(KEY + "bad", _raw("bad", [0, 0, 5, 0, 5, 5], value=1.5))], 0)
    assert c.store.refused["range"] == 1
    assert not c.store.kept


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="pan_min_deg"):
        RegardConfig(pan_min_deg=30, pan_max_deg=10)
    with pytest.raises(ValueError, match="range_min_m"):
        RegardConfig(range_min_m=30, range_max_m=10)
    with pytest.raises(ValueError, match=r"hfov_deg\s+Input should be a finite number"):
        RegardConfig(hfov_deg=math.nan)


def test_the_map_recentres_and_keeps_far_votes_within_the_window() -> None:
    c = core(map_size_m=40.0, recentre_m=5.0)
    c.store.offer(KEY + "goal", vote("goal", [(square(60, 0), 1.0)], ttl_s=100.0), 0)
    command(c, 0, ORIGIN)
    assert c.map.recentred == 1
    cmd = command(c, NS, Pose2D(x=50.0, y=0.0, theta=0.0))  # the vehicle came near it
    assert c.map.recentred == 2
    assert cmd.pan == pytest.approx(0.0, abs=math.radians(1.0))


# --------------------------------------------------------------------------- Figure 4


def test_figure4_looks_along_the_route_and_away_from_the_obstacles(tmp_path: Path) -> None:
    from damn.figure4 import compute_figure4, render_figure4_png

    r = compute_figure4()
    c = r.contributions
    assert max(c, key=lambda k: c[k]) == "look_along_route"
    assert c["look_away_from_obstacles"] <= 0.0 <= c["look_goal"]
    # The chosen image holds the route strip's middle; looking straight at the obstacle
    # on the left, or at the goal strip beyond it, scores less.
    h, grid = r.core.head, r.core.grid
    assert h.in_view([9.0], [0.0], r.command.pan, r.command.tilt)[0]
    for x, y in [(7.0, 3.25), (10.0, 4.5)]:
        ip, it = grid.nearest_index(*h.aim(x, y))
        assert r.fused[ip, it] < r.decision["score"] - 0.02
    png = tmp_path / "figure4.png"
    render_figure4_png(r, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.integration  # runs `damn` as a child process
def test_figure4_cli_prints_json(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "damn", "figure4", "--json", "--out", str(tmp_path / "f.png")],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    d = json.loads(out.stdout)
    assert d["candidates"] == 69 * 13
    assert -10 < d["pan_deg"] < 20
    assert (tmp_path / "f.png").exists()
