"""Simulator core for DAMN: scenarios, a kinematic vehicle, a range sensor and rendering.

Pure numpy + pydantic; the simulator process wraps :class:`World` and talks over the bus.
See :mod:`damn.sim.world` for frames and units.

- :mod:`damn.sim.scenario`: the scenario schema and scenario TOML files.
- :mod:`damn.sim.generate`: scenario generation (``gen:<kind>:<seed>``).
- :mod:`damn.sim.world`: the world dynamics (obstacles, vehicle, sensor, collisions).
- :mod:`damn.sim.render`: trajectory plots.
- :mod:`damn.sim.node`: the simulator process on the bus.
"""

from damn.sim.generate import (
    HARD_KINDS,
    SCENARIO_KINDS,
    ScenarioKind,
    free_path_exists,
    generate_scenario,
)
from damn.sim.render import render_trajectory_png
from damn.sim.scenario import (
    CircleObstacle,
    PolygonObstacle,
    Pose,
    Road,
    RoadProjection,
    Scenario,
    ScenarioError,
    SensorParams,
    VehicleParams,
    load_scenario,
    save_scenario,
    scenario_to_toml,
)
from damn.sim.world import ObstacleMap, RangeScan, VehicleState, World, obstacle_points

__all__ = [
    "HARD_KINDS",
    "SCENARIO_KINDS",
    "CircleObstacle",
    "ObstacleMap",
    "PolygonObstacle",
    "Pose",
    "RangeScan",
    "Road",
    "RoadProjection",
    "Scenario",
    "ScenarioError",
    "ScenarioKind",
    "SensorParams",
    "VehicleParams",
    "VehicleState",
    "World",
    "free_path_exists",
    "generate_scenario",
    "load_scenario",
    "obstacle_points",
    "render_trajectory_png",
    "save_scenario",
    "scenario_to_toml",
]
