"""Simulator core for DAMN: scenarios, a kinematic vehicle, a range sensor and rendering.

Pure numpy + pydantic; the simulator process wraps :class:`World` and talks over the bus.
See :mod:`damn.sim.world` for frames and units.

- :mod:`damn.sim.obstacles`: obstacle shapes and their geometry (signed distance, rays).
- :mod:`damn.sim.scenario`: the scenario schema.
- :mod:`damn.sim.generate`: scenario generation (``gen:<kind>:<seed>``).
- :mod:`damn.sim.files`: scenario TOML files (``load_scenario`` also reads ``gen:`` specs).
- :mod:`damn.sim.world`: the world dynamics (vehicle, sensor, collisions).
- :mod:`damn.sim.render`: trajectory plots.
- :mod:`damn.sim.node`: the simulator process on the bus.
"""

from damn.sim.files import ScenarioError, load_scenario, save_scenario, scenario_to_toml
from damn.sim.generate import (
    HARD_KINDS,
    SCENARIO_KINDS,
    ScenarioKind,
    free_path_exists,
    generate_scenario,
)
from damn.sim.obstacles import CircleObstacle, ObstacleMap, PolygonObstacle
from damn.sim.render import render_trajectory_png
from damn.sim.scenario import (
    Pose,
    Road,
    RoadProjection,
    Scenario,
    SensorParams,
    VehicleParams,
)
from damn.sim.world import SimScan, SimState, World, obstacle_points

__all__ = [
    "HARD_KINDS",
    "SCENARIO_KINDS",
    "CircleObstacle",
    "ObstacleMap",
    "PolygonObstacle",
    "Pose",
    "Road",
    "RoadProjection",
    "Scenario",
    "ScenarioError",
    "ScenarioKind",
    "SensorParams",
    "SimScan",
    "SimState",
    "VehicleParams",
    "World",
    "free_path_exists",
    "generate_scenario",
    "load_scenario",
    "obstacle_points",
    "render_trajectory_png",
    "save_scenario",
    "scenario_to_toml",
]
