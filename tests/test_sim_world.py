"""Tests for the simulator core (damn.sim.world, damn.sim.render, damn.scenarios)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from damn.scenarios import list_scenarios, scenario_path
from damn.sim import (
    HARD_KINDS,
    SCENARIO_KINDS,
    CircleObstacle,
    ObstacleMap,
    PolygonObstacle,
    Pose,
    Road,
    Scenario,
    ScenarioError,
    SensorParams,
    SimScan,
    VehicleParams,
    World,
    free_path_exists,
    generate_scenario,
    load_scenario,
    obstacle_points,
    render_trajectory_png,
    save_scenario,
    scenario_to_toml,
)
from damn.sim.files import UnknownScenario, scenario_catalog

REQUIRED_SCENARIOS = {"default", "average_trap", "u_trap", "corridor", "clutter"}


def open_field(
    *,
    circles: list[CircleObstacle] | None = None,
    polygons: list[PolygonObstacle] | None = None,
    start: Pose | None = None,
    walls: bool = False,
    vehicle: VehicleParams | None = None,
    sensor: SensorParams | None = None,
) -> Scenario:
    """A big arena (no walls by default) for physics and sensor tests."""
    return Scenario(
        name="test",
        bounds=(-50.0, -50.0, 50.0, 50.0),
        start=start or Pose(x=0.0, y=0.0, theta=0.0),
        goal=(40.0, 0.0),
        bounds_are_walls=walls,
        circles=circles or [],
        polygons=polygons or [],
        vehicle=vehicle or VehicleParams(),
        sensor=sensor or SensorParams(),
    )


def drive(world: World, seconds: float, curvature: float, speed: float, dt: float = 0.05) -> None:
    for _ in range(round(seconds / dt)):
        world.step(dt, curvature, speed)


# ----------------------------------------------------------------------------- validation


def test_negative_radius_names_field() -> None:
    with pytest.raises(ValidationError) as exc:
        CircleObstacle(x=0.0, y=0.0, radius=-1.0)
    assert "radius" in str(exc.value)


def test_polygon_needs_three_points() -> None:
    with pytest.raises(ValidationError) as exc:
        PolygonObstacle(points=[(0.0, 0.0), (1.0, 1.0)])
    assert "points" in str(exc.value)


def test_polygon_zero_area_rejected() -> None:
    with pytest.raises(ValidationError, match="zero area"):
        PolygonObstacle(points=[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)])


def test_unknown_key_names_key() -> None:
    with pytest.raises(ValidationError) as exc:
        Scenario.model_validate(
            {
                "name": "x",
                "bounds": (0, 0, 10, 10),
                "start": {"x": 1, "y": 1},
                "goal": (5, 5),
                "colour": "red",
            }
        )
    assert "colour" in str(exc.value)
    assert "Extra inputs" in str(exc.value)


def test_road_validation() -> None:
    with pytest.raises(ValidationError) as exc:
        Road(points=[(0.0, 0.0), (1.0, 0.0)], width=0.0)
    assert "width" in str(exc.value)
    with pytest.raises(ValidationError) as exc:
        Road(points=[(0.0, 0.0)], width=3.0)
    assert "points" in str(exc.value)


def test_param_validation_names_fields() -> None:
    with pytest.raises(ValidationError) as exc:
        SensorParams(beams=0)
    assert "beams" in str(exc.value)
    with pytest.raises(ValidationError) as exc:
        VehicleParams(max_speed=-1.0)
    assert "max_speed" in str(exc.value)
    with pytest.raises(ValidationError) as exc:
        CircleObstacle(x=math.nan, y=0.0, radius=1.0)
    assert "x" in str(exc.value)


def test_scenario_bounds_start_goal_checked() -> None:
    with pytest.raises(ValidationError, match="bounds"):
        Scenario(name="x", bounds=(10, 0, 0, 10), start=Pose(x=1, y=1), goal=(5, 5))
    with pytest.raises(ValidationError, match="goal"):
        Scenario(name="x", bounds=(0, 0, 10, 10), start=Pose(x=1, y=1), goal=(50, 5))
    with pytest.raises(ValidationError, match=r"start .* circles\[0\]"):
        Scenario(
            name="x",
            bounds=(0, 0, 10, 10),
            start=Pose(x=1, y=1),
            goal=(5, 5),
            circles=[CircleObstacle(x=1.2, y=1.0, radius=0.5)],
        )
    with pytest.raises(ValidationError, match=r"goal .* polygons\[0\]"):
        Scenario(
            name="x",
            bounds=(0, 0, 10, 10),
            start=Pose(x=1, y=1),
            goal=(5, 5),
            polygons=[PolygonObstacle(points=[(4, 4), (6, 4), (6, 6), (4, 6)])],
        )


def test_models_are_frozen() -> None:
    c = CircleObstacle(x=0.0, y=0.0, radius=1.0)
    with pytest.raises(ValidationError):
        c.radius = 2.0


def test_load_scenario_error_names_file_and_nested_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "bounds = [0, 0, 10, 10]\ngoal = [5, 5]\n[start]\nx = 1\ny = 1\n"
        "[[circles]]\nx = 3\ny = 3\nradius = -0.5\n"
    )
    with pytest.raises(ScenarioError) as exc:
        load_scenario(bad)
    msg = str(exc.value)
    assert "bad.toml" in msg
    assert "circles.0.radius" in msg
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(ScenarioError, match="invalid TOML"):
        load_scenario(str(broken))


def test_load_scenario_name_defaults_to_stem(tmp_path: Path) -> None:
    f = tmp_path / "my_map.toml"
    f.write_text("bounds = [0, 0, 10, 10]\ngoal = [5, 5]\n[start]\nx = 1\ny = 1\n")
    sc = load_scenario(f)
    assert sc.name == "my_map"
    assert sc.vehicle == VehicleParams()
    assert sc.sensor.fov == pytest.approx(math.pi)


def test_a_scenario_extends_another(tmp_path: Path) -> None:
    base = tmp_path / "base.toml"
    base.write_text(
        "bounds = [0, 0, 10, 10]\ngoal = [9, 9]\n[start]\nx = 1\ny = 1\ntheta = 0.5\n"
        "[vehicle]\nmax_speed = 1.0\nradius = 0.3\n"
        "[[circles]]\nx = 5\ny = 5\nradius = 0.5\n"
    )
    child = tmp_path / "sub" / "child.toml"
    child.parent.mkdir()
    child.write_text(
        'extends = "../base.toml"\n[start]\nx = 2\n[vehicle]\nmax_speed = 2.0\n'
        "[[circles]]\nx = 3\ny = 3\nradius = 0.4\n"
    )
    sc = load_scenario(child)
    assert sc.name == "child"
    assert sc.goal == (9.0, 9.0)
    assert (sc.start.x, sc.start.y, sc.start.theta) == (2.0, 1.0, 0.5)  # a table: key by key
    assert (sc.vehicle.max_speed, sc.vehicle.radius) == (2.0, 0.3)
    assert [(c.x, c.y) for c in sc.circles] == [(3.0, 3.0)]  # an array: replaced
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "loop.toml"\n')
    with pytest.raises(ScenarioError, match="extends itself"):
        load_scenario(loop)
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "base.toml"\n[start]\nx = "far"\n')
    with pytest.raises(ScenarioError, match=r"(?s)bad\.toml.*start\.x"):
        load_scenario(bad)


def test_south_branch_is_the_default_started_late() -> None:
    default, south = load_scenario("default"), load_scenario("south_branch")
    assert south.circles == default.circles
    assert south.polygons == default.polygons
    assert south.goal == default.goal
    assert south.start.x > 25.0 > default.start.x


# ----------------------------------------------------------------------------- bundled


def test_bundled_scenarios_listed() -> None:
    assert set(list_scenarios()) >= REQUIRED_SCENARIOS
    assert scenario_path("default") == scenario_path("default.toml")
    with pytest.raises(FileNotFoundError, match="available"):
        scenario_path("no_such_scenario")
    with pytest.raises(ValueError, match=r"invalid scenario name '\.\./etc/passwd'"):
        scenario_path("../etc/passwd")


@pytest.mark.parametrize(
    ("name", "hint"),
    [
        ("defualt", "did you mean 'default'?"),
        ("nosuch", "known: average_trap"),
        ("x.toml", "x.toml"),
    ],
)
def test_an_unknown_scenario_is_one_clear_error(name: str, hint: str) -> None:
    """Every bad name is a ScenarioError (still a FileNotFoundError) that names the known
    scenarios and the generator form, with the closest name for a typo."""
    with pytest.raises(UnknownScenario) as info:
        load_scenario(name)
    assert isinstance(info.value, ScenarioError | FileNotFoundError)
    assert hint in str(info.value)
    if not name.endswith(".toml"):
        assert "gen:FAMILY:SEED" in str(info.value)
        assert "dead_end" in str(info.value)
    with pytest.raises(ScenarioError, match=r"did you mean 'gen:clutter:3'\?"):
        load_scenario("gen:clutr:3")


def test_the_catalog_lists_every_scenario_and_family() -> None:
    rows = dict(scenario_catalog())
    assert set(list_scenarios()) | {f"gen:{k}:SEED" for k in SCENARIO_KINDS + HARD_KINDS} == set(
        rows
    )
    assert all(rows.values())  # each with its description


@pytest.mark.parametrize("name", sorted(list_scenarios()))
def test_bundled_scenario_loads_and_is_free(name: str) -> None:
    sc = load_scenario(name)
    assert sc.name == name
    assert sc == load_scenario(scenario_path(name))
    assert sc.point_clearance(sc.start.x, sc.start.y) > 0.2
    assert sc.point_clearance(*sc.goal) > 0.2
    assert free_path_exists(sc)
    world = World(sc)
    assert world.collisions == 0
    assert not world.in_collision


def test_default_scenario_shape() -> None:
    sc = load_scenario("default")
    assert sc.road is not None
    assert sc.road.width == pytest.approx(4.0)
    assert sc.road.points[0] == (0.0, 0.0)
    assert sc.road.points[-1][0] == pytest.approx(40.0, abs=2.0)
    assert sc.goal == pytest.approx(sc.road.points[-1])
    assert (sc.start.x, sc.start.y, sc.start.theta) == (0.0, 0.0, 0.0)
    assert 8 <= len(sc.circles) + len(sc.polygons) <= 12
    # Some obstacles sit on the road so the straight line to the goal is blocked.
    omap = ObstacleMap(sc.circles, sc.polygons)
    xs = np.linspace(0.0, 40.0, 801)
    assert np.min(omap.signed_distances(xs, np.zeros_like(xs))) < sc.vehicle.radius


def test_average_trap_blocks_the_straight_line() -> None:
    sc = load_scenario("average_trap")
    assert len(sc.circles) + len(sc.polygons) == 1
    gx, gy = sc.goal
    xs = np.linspace(sc.start.x, gx, 400)
    ys = np.linspace(sc.start.y, gy, 400)
    assert np.min(ObstacleMap(sc.circles, sc.polygons).signed_distances(xs, ys)) < 0.0
    # Averaging a hard-left and a hard-right swerve means driving straight: a collision.
    world = World(sc)
    kmax = sc.vehicle.max_curvature
    for _ in range(400):
        world.step(0.05, 0.5 * (kmax + -kmax), sc.vehicle.max_speed)
    assert world.collisions == 1
    assert not world.goal_reached


@pytest.mark.parametrize("name", sorted(list_scenarios()))
def test_toml_round_trip(name: str, tmp_path: Path) -> None:
    sc = load_scenario(name)
    out = tmp_path / f"{name}.toml"
    save_scenario(sc, out)
    assert load_scenario(out) == sc
    assert scenario_to_toml(load_scenario(out)) == scenario_to_toml(sc)


# ----------------------------------------------------------------------------- dynamics


def test_straight_drive_reaches_commanded_speed() -> None:
    world = World(open_field())
    drive(world, 4.0, 0.0, 1.0)
    s = world.state
    assert s.speed == pytest.approx(1.0, abs=1e-3)
    assert s.y == pytest.approx(0.0, abs=1e-12)
    assert s.theta == pytest.approx(0.0, abs=1e-12)
    x0 = s.x
    drive(world, 1.0, 0.0, 1.0)
    assert world.state.x - x0 == pytest.approx(1.0, abs=2e-3)
    assert world.state.t == pytest.approx(5.0)
    assert world.distance_travelled == pytest.approx(world.state.x)
    # The lag means it has not gone the full 5 m.
    assert world.state.x < 5.0


def test_actuator_lag_and_rate_limits() -> None:
    vp = VehicleParams()
    world = World(open_field(vehicle=vp))
    world.step(0.1, 0.4, 1.2)
    s = world.state
    assert 0.0 < s.curvature <= vp.max_curvature_rate * 0.1 + 1e-12
    assert 0.0 < s.speed <= vp.max_accel * 0.1 + 1e-12
    # Without rate limits the first-order lag alone governs the response.
    fast = VehicleParams(max_accel=100.0, max_curvature_rate=100.0)
    world = World(open_field(vehicle=fast))
    world.step(fast.speed_time_constant, 0.0, 1.0)
    assert world.state.speed == pytest.approx(1.0 - math.exp(-1.0), rel=1e-6)


def test_commands_are_clipped_to_limits() -> None:
    vp = VehicleParams()
    world = World(open_field(vehicle=vp))
    drive(world, 6.0, 5.0, 10.0)
    assert world.state.curvature == pytest.approx(vp.max_curvature, abs=1e-6)
    assert world.state.speed == pytest.approx(vp.max_speed, abs=1e-4)
    world = World(open_field(vehicle=vp))
    drive(world, 3.0, -5.0, -2.0)
    assert world.state.curvature == pytest.approx(-vp.max_curvature, abs=1e-6)
    assert world.state.speed == pytest.approx(-vp.max_reverse_speed, abs=1e-4)
    world = World(open_field(vehicle=VehicleParams(max_reverse_speed=0.0)))
    drive(world, 3.0, 0.0, -2.0)
    assert world.state.speed == 0.0  # a vehicle that cannot reverse
    rev = VehicleParams(max_reverse_speed=0.5)
    world = World(open_field(vehicle=rev))
    drive(world, 5.0, 0.0, -2.0)
    assert world.state.speed == pytest.approx(-0.5, abs=1e-4)
    assert world.state.x < 0.0


def test_constant_left_curvature_traces_circle() -> None:
    k = 0.4
    world = World(open_field())
    drive(world, 3.0, k, 1.0)  # settle the actuators
    s = world.state
    assert s.curvature == pytest.approx(k, abs=1e-6)
    # Centre of the turn is to the LEFT of the heading at distance 1/k.
    cx = s.x - math.sin(s.theta) / k
    cy = s.y + math.cos(s.theta) / k
    theta0 = s.theta
    d0 = world.distance_travelled
    n0 = world.trajectory.shape[0]
    drive(world, 2.0 * math.pi / k, k, 1.0)  # about one full lap at 1 m/s
    pts = world.trajectory[n0:, :2]
    radii = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
    assert np.max(np.abs(radii - 1.0 / k)) < 1e-3
    # CCW (left) turn: heading grew by k * arc length, about one full turn.
    turned = k * (world.distance_travelled - d0)
    assert turned == pytest.approx(2.0 * math.pi, abs=0.01)
    assert math.remainder(world.state.theta - theta0 - turned, 2 * math.pi) == pytest.approx(
        0.0, abs=1e-6
    )
    cross = (pts[1:, 0] - cx) * (pts[:-1, 1] - cy) - (pts[1:, 1] - cy) * (pts[:-1, 0] - cx)
    assert np.all(cross < 0)  # successive radius vectors rotate counter-clockwise


def test_large_dt_uses_substeps() -> None:
    a = World(open_field())
    b = World(open_field())
    drive(a, 4.0, 0.3, 1.0, dt=0.01)
    drive(b, 4.0, 0.3, 1.0, dt=0.5)
    assert a.state.x == pytest.approx(b.state.x, abs=1e-2)
    assert a.state.y == pytest.approx(b.state.y, abs=1e-2)


def test_step_rejects_bad_input() -> None:
    world = World(open_field())
    with pytest.raises(ValueError, match=r"dt must be >= 0 s, got -0\.1"):
        world.step(-0.1, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"non-finite step input: dt=0\.1, curvature=nan"):
        world.step(0.1, math.nan, 1.0)
    assert world.step(0.0, 0.0, 1.0) == world.state


# ----------------------------------------------------------------------------- determinism


def _noisy_run(seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    sc = load_scenario("clutter").model_copy(update={"sensor": SensorParams(noise_std=0.05)})
    world = World(sc, seed=seed)
    scans = []
    for i in range(60):
        world.step(0.05, 0.3 * math.sin(0.1 * i), 1.0)
        scans.append(world.scan().ranges)
    return world.trajectory, scans


def test_same_seed_is_deterministic() -> None:
    t1, s1 = _noisy_run(7)
    t2, s2 = _noisy_run(7)
    assert np.array_equal(t1, t2)
    assert all(np.array_equal(a, b) for a, b in zip(s1, s2, strict=True))


def test_different_seed_changes_noise() -> None:
    t1, s1 = _noisy_run(1)
    t2, s2 = _noisy_run(2)
    assert np.array_equal(t1, t2)  # the dynamics are noise-free
    assert any(not np.array_equal(a, b) for a, b in zip(s1, s2, strict=True))


# ----------------------------------------------------------------------------- sensing


def test_scan_sees_circle_dead_ahead() -> None:
    sc = open_field(circles=[CircleObstacle(x=5.0, y=0.0, radius=0.5)])
    scan = World(sc).scan()
    assert isinstance(scan, SimScan)
    assert scan.ranges.dtype == np.float32
    assert scan.ranges.shape == (61,)
    assert scan.angle_min == pytest.approx(-math.pi / 2)
    assert scan.angles()[-1] == pytest.approx(math.pi / 2)
    assert scan.angles()[30] == pytest.approx(0.0, abs=1e-12)
    assert scan.ranges[30] == pytest.approx(4.5, abs=1e-3)
    assert np.all(np.delete(scan.ranges, 30) <= scan.max_range)
    pts = obstacle_points(scan)
    assert pts.shape[1] == 2
    assert np.min(np.hypot(pts[:, 0] - 4.5, pts[:, 1])) < 1e-3
    # Every hit point lies on the circle.
    assert np.allclose(np.hypot(pts[:, 0] - 5.0, pts[:, 1]), 0.5, atol=1e-4)


def test_scan_is_relative_to_heading() -> None:
    sc = open_field(
        circles=[CircleObstacle(x=0.0, y=5.0, radius=0.5)],
        start=Pose(x=0.0, y=0.0, theta=math.pi / 2),
    )
    scan = World(sc).scan()
    assert scan.pose.theta == pytest.approx(math.pi / 2)
    assert scan.ranges[30] == pytest.approx(4.5, abs=1e-3)
    pts = obstacle_points(scan)
    assert np.all(pts[:, 0] > 0.0)  # ahead, in the vehicle frame


def test_scan_left_is_positive_angle() -> None:
    sc = open_field(circles=[CircleObstacle(x=0.0, y=3.0, radius=0.5)])
    scan = World(sc).scan()
    assert scan.ranges[-1] == pytest.approx(2.5, abs=1e-3)  # +90 deg = left
    assert scan.ranges[0] == scan.max_range
    pts = obstacle_points(scan)
    assert np.all(pts[:, 1] > 0.0)


def test_scan_nothing_beyond_max_range() -> None:
    sc = open_field(circles=[CircleObstacle(x=8.6, y=0.0, radius=0.5)])
    scan = World(sc).scan()
    assert np.all(scan.ranges == np.float32(scan.max_range))
    assert obstacle_points(scan).shape == (0, 2)


def test_scan_sees_polygon_and_walls() -> None:
    box = PolygonObstacle(points=[(3.0, -1.0), (4.0, -1.0), (4.0, 1.0), (3.0, 1.0)])
    scan = World(open_field(polygons=[box])).scan()
    assert scan.ranges[30] == pytest.approx(3.0, abs=1e-6)
    walled = Scenario(
        name="walls", bounds=(-1.0, -3.0, 6.0, 3.0), start=Pose(x=0.0, y=0.0), goal=(5.0, 0.0)
    )
    scan = World(walled).scan()
    assert scan.ranges[30] == pytest.approx(6.0, abs=1e-6)
    assert scan.ranges[0] == pytest.approx(3.0, abs=1e-6)
    assert scan.ranges[-1] == pytest.approx(3.0, abs=1e-6)


def test_scan_noise_clipped() -> None:
    sc = open_field(
        circles=[CircleObstacle(x=0.6, y=0.0, radius=0.2)],
        sensor=SensorParams(noise_std=1.0),
    )
    world = World(sc, seed=3)
    for _ in range(20):
        r = world.scan().ranges
        assert np.all(r >= 0.0)
        assert np.all(r <= 8.0)


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-6.0, 6.0),
    cy=st.floats(-6.0, 6.0),
    radius=st.floats(0.1, 2.0),
    theta=st.floats(-math.pi, math.pi),
)
def test_scan_hits_lie_on_surfaces(cx: float, cy: float, radius: float, theta: float) -> None:
    if math.hypot(cx, cy) <= radius + 0.01:
        return
    sc = open_field(
        circles=[CircleObstacle(x=cx, y=cy, radius=radius)],
        polygons=[PolygonObstacle(points=[(-3.0, -7.0), (3.0, -7.5), (0.0, -6.0)])],
        start=Pose(x=0.0, y=0.0, theta=theta),
        sensor=SensorParams(beams=90, fov=2 * math.pi),
    )
    world = World(sc)
    scan = world.scan()
    hits = scan.ranges < scan.max_range
    # No beam is shorter than the distance to the nearest surface ...
    nearest = world.obstacles.signed_distance(0.0, 0.0)
    assert np.all(scan.ranges >= nearest - 1e-4)
    # ... and every return is on a surface.
    ang = scan.angles()[hits] + theta
    r = scan.ranges[hits].astype(np.float64)
    d = world.obstacles.signed_distances(r * np.cos(ang), r * np.sin(ang))
    assert np.all(np.abs(d) < 1e-3)


# ----------------------------------------------------------------------------- collisions


def test_driving_into_obstacle_counts_one_collision_and_stops() -> None:
    sc = open_field(circles=[CircleObstacle(x=4.0, y=0.0, radius=0.5)])
    world = World(sc)
    assert world.clearance() == pytest.approx(4.0 - 0.5 - 0.35)
    drive(world, 8.0, 0.0, 1.0)
    assert world.collisions == 1
    assert world.in_collision
    assert world.state.speed == 0.0
    x_stop = world.state.x
    assert x_stop == pytest.approx(4.0 - 0.5 - 0.35, abs=1e-3)
    assert -1e-3 <= world.min_clearance <= 0.0
    drive(world, 5.0, 0.0, 1.0)  # keep pushing
    assert world.collisions == 1
    assert world.state.x == pytest.approx(x_stop, abs=1e-9)
    assert world.state.speed == 0.0
    assert world.collision_points.shape == (1, 3)
    assert world.collision_points[0, 0] == pytest.approx(x_stop, abs=1e-6)


def test_each_contact_episode_counts_once() -> None:
    sc = open_field(
        circles=[CircleObstacle(x=3.0, y=0.0, radius=0.5)],
        vehicle=VehicleParams(max_reverse_speed=1.0),
    )
    world = World(sc)
    for episode in (1, 2, 3):
        drive(world, 5.0, 0.0, 1.0)
        assert world.collisions == episode
        drive(world, 2.0, 0.0, -1.0)  # back away: contact ends
        assert not world.in_collision
        assert world.clearance() > 0.0


def test_wall_contact_is_a_collision() -> None:
    sc = Scenario(
        name="box", bounds=(-2.0, -2.0, 5.0, 2.0), start=Pose(x=0.0, y=0.0), goal=(4.0, 1.0)
    )
    world = World(sc)
    drive(world, 10.0, 0.0, 1.0)
    assert world.collisions == 1
    assert world.state.x == pytest.approx(5.0 - 0.35, abs=1e-3)


def test_polygon_collision() -> None:
    box = PolygonObstacle(points=[(3.0, -1.0), (4.0, -1.0), (4.0, 1.0), (3.0, 1.0)])
    world = World(open_field(polygons=[box]))
    drive(world, 6.0, 0.0, 1.0)
    assert world.collisions == 1
    assert world.state.x == pytest.approx(3.0 - 0.35, abs=1e-3)


def test_min_clearance_tracked_when_passing() -> None:
    sc = open_field(circles=[CircleObstacle(x=5.0, y=1.5, radius=0.5)])
    world = World(sc)
    drive(world, 12.0, 0.0, 1.0)
    assert world.collisions == 0
    assert world.min_clearance == pytest.approx(1.5 - 0.5 - 0.35, abs=1e-3)
    assert world.clearance() > world.min_clearance


def test_goal_and_road_queries() -> None:
    sc = load_scenario("default")
    world = World(sc)
    assert world.distance_to_goal() == pytest.approx(math.hypot(*sc.goal))
    assert not world.goal_reached
    off = world.road_offset()
    assert off is not None
    assert off[0] == pytest.approx(0.0)
    assert off[1] == pytest.approx(0.0)
    left = world.road_offset(5.0, 1.0)
    right = world.road_offset(5.0, -1.0)
    assert left is not None
    assert right is not None
    assert left[0] == pytest.approx(1.0)
    assert right[0] == pytest.approx(-1.0)
    assert sc.road is not None
    proj = sc.road.project(13.0, 0.5)
    assert proj.heading == pytest.approx(math.atan2(1.0, 6.0))
    assert proj.offset == pytest.approx(0.0, abs=1e-9)
    assert 12.0 < proj.station < 14.0
    assert World(open_field()).road_offset() is None


def test_goal_reached_latches() -> None:
    sc = Scenario(
        name="g", bounds=(-5.0, -5.0, 20.0, 5.0), start=Pose(x=0.0, y=0.0), goal=(3.0, 0.0)
    )
    world = World(sc)
    drive(world, 10.0, 0.0, 1.0)
    assert world.goal_reached
    assert world.goal_time is not None
    assert 0.0 < world.goal_time < 10.0
    assert world.distance_to_goal() > sc.goal_tolerance  # drove past; still latched
    assert world.done
    m = world.metrics()
    assert m["goal_reached"] == 1.0
    assert m["collisions"] == 0.0


# ----------------------------------------------------------------------------- rendering


def test_render_writes_png(tmp_path: Path) -> None:
    sc = load_scenario("default")
    world = World(sc)
    drive(world, 5.0, 0.1, 1.0)
    out = tmp_path / "traj.png"
    render_trajectory_png(
        sc,
        world.trajectory,
        out,
        title="test run",
        extra={"other": world.trajectory[:, :2] + [0.0, 1.0]},
        collision_points=[[3.0, 0.0]],
    )
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 300
    assert height > 100


def test_render_rejects_bad_shape(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="trajectory_xy"):
        render_trajectory_png(load_scenario("u_trap"), np.zeros(5), tmp_path / "x.png")


# ----------------------------------------------------------------------------- generation


@pytest.mark.parametrize("kind", SCENARIO_KINDS + HARD_KINDS)
def test_generate_scenario_deterministic_and_free(kind: str) -> None:
    assert generate_scenario(kind, 3) == generate_scenario(kind, 3)
    assert generate_scenario(kind, 3) != generate_scenario(kind, 4)
    for seed in range(5):
        sc = generate_scenario(kind, seed)
        assert sc.point_clearance(sc.start.x, sc.start.y) > 0.0
        assert sc.point_clearance(*sc.goal) > 0.0
        assert free_path_exists(sc)
        world = World(sc)
        assert world.collisions == 0


@pytest.mark.parametrize("seed", range(5))
def test_a_dead_end_is_narrower_than_a_u_turn_and_the_goal_behind(seed: int) -> None:
    sc = generate_scenario("dead_end", seed)
    vp = sc.vehicle
    ys = [y for p in sc.polygons[1:] for _, y in p.points]
    inner = min(y for y in ys if y > 0) - max(y for y in ys if y < 0)
    assert inner < 2.0 * (1.0 / vp.max_curvature + vp.radius)  # no U-turn inside
    assert sc.goal[0] < sc.start.x - 5.0


@pytest.mark.parametrize("seed", range(5))
def test_a_tight_gap_is_nearer_than_an_s_turn_allows(seed: int) -> None:
    sc = generate_scenario("tight_gap", seed)
    wall_x = min(x for p in sc.polygons for x, _ in p.points)
    lower, upper = sorted(sc.polygons, key=lambda p: min(y for _, y in p.points))
    gap_y = 0.5 * (max(y for _, y in lower.points) + min(y for _, y in upper.points))
    r = 1.0 / sc.vehicle.max_curvature
    # An S of two arcs of radius r shifting sideways by h needs 2 sqrt(r^2 - (r - h/2)^2)
    # ahead (h < 2r), or more; the wall is nearer than that, less the vehicle's radius.
    h = abs(gap_y - sc.start.y)
    need = 2.0 * math.sqrt(r * r - (r - h / 2) ** 2) if h < 2 * r else 2.0 * r
    assert wall_x - sc.start.x - sc.vehicle.radius < need


def test_generate_scenario_unknown_kind() -> None:
    with pytest.raises(ValueError, match="unknown scenario kind"):
        generate_scenario("maze", 0)


def test_with_random_clutter() -> None:
    base = load_scenario("default")
    a = base.with_random_clutter(5, 10)
    assert a == base.with_random_clutter(5, 10)
    assert len(a.circles) == len(base.circles) + 10
    assert a.point_clearance(a.start.x, a.start.y) > 0.0
    assert a.point_clearance(*a.goal) > 0.0


def test_free_path_detects_blocked_arena() -> None:
    wall = PolygonObstacle(points=[(4.0, -3.0), (5.0, -3.0), (5.0, 3.0), (4.0, 3.0)])
    sc = Scenario(
        name="blocked",
        bounds=(-1.0, -3.0, 10.0, 3.0),
        start=Pose(x=0.0, y=0.0),
        goal=(8.0, 0.0),
        polygons=[wall],
    )
    assert not free_path_exists(sc)


# ----------------------------------------------------------------------------- drivability


def reactive_command(
    world: World, *, lookahead: float = 6.0, margin: float = 0.25
) -> tuple[float, float]:
    """Test-only reactive controller: among candidate arcs, prefer those with long free
    length and clearance (from the scan's obstacle points), close to the pure-pursuit
    curvature toward the goal, and close to the current curvature (commit to a side)."""
    vp = world.scenario.vehicle
    pts = obstacle_points(world.scan())
    ks = np.linspace(-vp.max_curvature, vp.max_curvature, 21)
    s = np.arange(0.1, lookahead + 1e-9, 0.1)  # arc length samples (m)
    kk = np.where(np.abs(ks) < 1e-9, 1e-9, ks)[:, None]
    ax = np.sin(kk * s) / kk  # arc points, vehicle frame (m)
    ay = (1.0 - np.cos(kk * s)) / kk
    if pts.shape[0]:
        d = np.min(np.hypot(ax[:, :, None] - pts[:, 0], ay[:, :, None] - pts[:, 1]), axis=2)
    else:
        d = np.full(ax.shape, np.inf)
    blocked = d < vp.radius + margin
    free_len = np.where(blocked.any(axis=1), s[np.argmax(blocked, axis=1)], lookahead)
    clear = np.minimum(d.min(axis=1), 2.0)
    state = world.state
    gx, gy = world.scenario.goal
    bearing = math.remainder(math.atan2(gy - state.y, gx - state.x) - state.theta, 2 * math.pi)
    ld = min(max(world.distance_to_goal(), 1.0), 3.0)
    k_goal = float(np.clip(2.0 * math.sin(bearing) / ld, -vp.max_curvature, vp.max_curvature))
    score = (
        3.0 * free_len / lookahead
        + 0.5 * clear
        - 2.0 * np.abs(ks - k_goal)
        - 1.0 * np.abs(ks - state.curvature)
    )
    i = int(np.argmax(score))
    speed = vp.max_speed * min(1.0, free_len[i] / lookahead) * (0.5 if clear[i] < 0.6 else 1.0)
    return float(ks[i]), max(speed, 0.2)


def run_reactive(sc: Scenario, dt: float = 0.05) -> World:
    world = World(sc)
    while not world.done and world.collisions == 0:
        world.step(dt, *reactive_command(world))
    return world


def test_default_scenario_is_drivable_by_reactive_controller() -> None:
    sc = load_scenario("default")
    world = run_reactive(sc)
    assert world.goal_reached
    assert world.collisions == 0
    assert world.min_clearance > 0.0
    assert world.goal_time is not None
    assert world.goal_time < sc.time_limit


def test_average_trap_cleared_by_committing_to_one_side() -> None:
    world = run_reactive(load_scenario("average_trap"))
    assert world.goal_reached
    assert world.collisions == 0
