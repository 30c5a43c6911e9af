"""A third kind of arbiter written as a core alone: joint (curvature, speed) fusion.

The core (:mod:`damn.arbiters.joint`) is unit-tested without a bus, then hosted
by the generic arbiter node from a deployment file: ``damn check`` accepts the
file and refuses a behavior over the wrong grid, and the mission runs end to
end over Zenoh.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from behaviors.joint import JointAvoid, JointSeek

from damn import Inputs, bump2d
from damn.arbiters import ArbiterNode
from damn.arbiters.joint import JointCore
from damn.deploy import DeploymentError, validate
from damn.messages import (
    DriveCommand,
    GridVotes,
    Pose2D,
    RangeScan,
    VehicleState,
    VoteHeader,
    pack_f32,
    space_spec,
)

ROOT = Path(__file__).resolve().parent.parent
NS = 1_000_000_000
T0 = 1_800_000_000 * NS
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def grid_vote(core: JointCore, name: str, desired: tuple[float, float], **kw: float) -> GridVotes:
    votes = bump2d(core.grid, desired, (0.1, 0.4))
    return GridVotes(
        header=VoteHeader(source=name, seq=1, stamp_ns=T0, pose=ORIGIN, **kw),
        x=space_spec(core.grid.x),
        y=space_spec(core.grid.y),
        votes=pack_f32(votes.ravel()),
    )


def test_joint_core_picks_the_supported_pair_and_reports_it() -> None:
    core = JointCore("drive", {"max_curvature": 0.5, "max_speed": 1.5, "speed_bins": 16})
    ks, vs = core.grid.values
    k0, v0 = float(ks[30]), float(vs[8])  # bin centers: the peak is there exactly
    core.store.offer("votes/drive/a", grid_vote(core, "a", (k0, v0)), T0)
    d = core.decide(T0, ORIGIN)
    cmd = d.commands["drive"]
    assert isinstance(cmd, DriveCommand)
    assert cmd.curvature == pytest.approx(k0, abs=1e-9)
    assert cmd.speed == pytest.approx(v0, abs=1e-9)
    (rep,) = d.reports
    assert rep.status == "ok"
    assert rep.chosen_index == [30, 8]
    assert rep.axes == core.axes
    assert rep.decision == {"curvature": cmd.curvature, "speed": cmd.speed}
    assert len(rep.smoothed) == 4 * core.grid.n
    assert rep.space is None
    assert rep.command is None


def test_joint_core_weights_and_validity_come_from_the_store() -> None:
    core = JointCore("drive", {"weights": {"a": 3.0, "b": 1.0}, "smoothing_sigma_bins": 0.0})
    ks, vs = core.grid.values
    core.store.offer("votes/drive/a", grid_vote(core, "a", (float(ks[10]), float(vs[3]))), T0)
    core.store.offer("votes/drive/b", grid_vote(core, "b", (float(ks[40]), float(vs[12]))), T0)
    core.store.offer("votes/drive/old", grid_vote(core, "old", (0.0, 0.0), ttl_s=0.001), T0)
    d = core.decide(T0 + NS // 100, ORIGIN)
    statuses = {b.name: b.status for b in d.reports[0].behaviors}
    assert statuses == {"a": "valid", "b": "valid", "old": "unknown"}
    cmd = d.commands["drive"]
    assert isinstance(cmd, DriveCommand)
    # the heavier behavior wins
    assert cmd.curvature < 0
    assert cmd.speed < float(vs[8])
    wrong = JointCore("drive", {"speed_bins": 8})
    assert wrong.store.offer("votes/drive/a", grid_vote(core, "a", (0.0, 0.5)), T0) is None
    assert {b.status for b in wrong.decide(T0, ORIGIN).reports[0].behaviors} == {"space"}


def test_joint_avoid_couples_turn_and_speed() -> None:
    b = JointAvoid("avoid", max_curvature=0.5, stop_distance=1.0, horizon_s=2.0, margin=1.0)
    n = 181
    ranges = np.full(n, 30.0, dtype=np.float32)
    ranges[80:101] = 4.0  # a wall 4 m straight ahead, free to the sides
    scan = RangeScan(
        stamp_ns=T0,
        pose=ORIGIN,
        angle_min=-np.pi / 2,
        angle_increment=np.pi / (n - 1),
        max_range=30.0,
        ranges=ranges.tobytes(),
    )
    votes = b.vote(Inputs(scan=scan, state=None))
    assert votes is not None
    assert votes.shape == b.space.shape
    ks, vs = b.space.values
    straight, left = int(np.argmin(np.abs(ks))), int(np.argmin(np.abs(ks - 0.4)))
    fast, slow = int(np.argmin(np.abs(vs - 1.5))), int(np.argmin(np.abs(vs - 0.5)))
    assert votes[straight, fast] == -1.0  # 4 m ahead: cannot stop from 1.5 m/s (needs 4 m + margin)
    assert votes[straight, slow] > votes[straight, fast]  # slow is acceptable straight on
    assert votes[left, fast] == 1.0  # an open arc takes full speed


def test_joint_seek_wants_the_goal_arc_at_cruise_speed() -> None:
    b = JointSeek("seek", goal=[10.0, 10.0], max_curvature=0.5, cruise=1.0)
    state = VehicleState(stamp_ns=T0, pose=ORIGIN, speed=0.0, curvature=0.0)
    votes = b.vote(Inputs(state=state))
    assert votes is not None
    i, j = np.unravel_index(int(np.argmax(votes)), votes.shape)
    ks, vs = b.space.values
    # turn left toward the goal, at cruise
    assert ks[i] > 0.1
    assert abs(vs[j] - 1.0) <= 0.1


def test_damn_check_accepts_the_joint_deployment_and_refuses_a_wrong_grid(tmp_path: Path) -> None:
    dep = validate(ROOT / "deployments" / "joint.toml")
    arbiter = next(p for p in dep.process if p.name == "drive")
    assert arbiter.params["core"] == "damn.arbiters.joint:JointCore"
    node = ArbiterNode("drive", **arbiter.params)
    assert isinstance(node.cores[0], JointCore)
    text = (ROOT / "deployments" / "joint.toml").read_text()
    bad = tmp_path / "deployments" / "bad.toml"
    bad.parent.mkdir()
    bad.write_text(
        text.replace(
            "speed_bins = 16, max_speed = 1.5, goal", "speed_bins = 8, max_speed = 1.5, goal"
        )
    )
    with pytest.raises(DeploymentError) as e:
        validate(bad)
    assert "behavior 'seek' votes over" in str(e.value), str(e.value)


@pytest.mark.integration
def test_joint_mission_reaches_the_goal_over_zenoh(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            *(sys.executable, "-m", "damn", "demo", "--json", "--speedup", "5", "--headless"),
            *("--out", str(tmp_path), "--deployment", "deployments/joint.toml"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["reached_goal"] is True, s
    assert s["collisions"] == 0, s
