"""A package outside ``src/damn`` adds a command space, a core, behaviors and a deployment
(``tests/plugins/boat``: a boat's helm over heading x speed); damn takes it as it is.

As a user would: ``damn check`` accepts the deployment (and refuses it with a behavior
over other axes), ``damn up`` runs it over Zenoh and the helm's commands are what the
fusion written out here gives, ``damn record`` records it, and
``damn replay --rearbitrate`` re-decides the recording bit for bit.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from damn.messages import Command

from .harness import ROOT, damn_up

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

PLUGIN = ROOT / "tests" / "plugins" / "boat"
DEPLOYMENT = PLUGIN / "deployments" / "boat.toml"
NS = "boat"


def damn(
    *args: str, cwd: Path = ROOT, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "damn", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=120,
    )


def test_check_accepts_the_package_and_refuses_a_behavior_over_other_axes(tmp_path: Path) -> None:
    ok = damn("check", str(DEPLOYMENT))
    assert ok.returncode == 0, ok.stderr
    assert "3 processes" in ok.stdout
    copy = tmp_path / "boat"
    shutil.copytree(PLUGIN, copy)
    text = (copy / "deployments" / "boat.toml").read_text()
    odd = '{ kind = "heading", lo = -3.0, hi = 3.0, n = 61 }, { kind = "speed", lo = 0.0, hi = 3.0, n = 7 }'
    text = text.replace(
        'params = { space = "${space}", shoal', f"params = {{ space = [{odd}], shoal"
    )
    (copy / "deployments" / "boat.toml").write_text(text)
    bad = damn("check", str(copy / "deployments" / "boat.toml"))
    assert bad.returncode == 2
    assert "behavior 'shoal' votes over heading[-3, 3]/61" in bad.stderr
    assert "not arbiter 'helm''s heading" in bad.stderr


def expected_helm() -> tuple[float, float]:
    """The helm's command written out from the deployment: both behaviors' votes (as
    float32, as on the wire), the 0.8/0.2 weighted sum, smoothing around the heading
    circle (sigma 1.5 bins) and along speed (0.5 bins, ends replicated), the maximum and
    a parabola through it along each axis."""
    dep = tomllib.loads(DEPLOYMENT.read_text())
    (h, s) = dep["vars"]["space"]
    bearing, shoal = dep["vars"]["bearing"], dep["vars"]["shoal"]
    heading = np.linspace(h["lo"], h["hi"], h["n"])
    speed = np.linspace(s["lo"], s["hi"], s["n"])
    H, S = np.meshgrid(heading, speed, indexing="ij")

    def wrap(a: np.ndarray) -> np.ndarray:
        return (a + math.pi) % (2 * math.pi) - math.pi

    hold = 2 * np.exp(-(wrap(H - bearing) ** 2) / (2 * 0.5**2) - (S - 2.0) ** 2 / 2) - 1
    avoid = np.where(np.abs(wrap(H - shoal)) <= 0.35, -1.0, 0.0)
    fused = 0.8 * hold.astype(np.float32) + 0.2 * avoid.astype(np.float32)

    def kernel(sigma: float) -> np.ndarray:
        x = np.arange(-math.floor(4 * sigma), math.floor(4 * sigma) + 1)
        k = np.exp(-0.5 * (x / sigma) ** 2)
        return k / k.sum()

    k1 = kernel(1.5)
    r1 = (len(k1) - 1) // 2
    around = sum(k1[t + r1] * np.roll(fused, -t, axis=0) for t in range(-r1, r1 + 1))
    k2 = kernel(0.5)
    r2 = (len(k2) - 1) // 2
    padded = np.pad(around, ((0, 0), (r2, r2)), mode="edge")
    smoothed = sum(k2[t + r2] * padded[:, r2 + t : r2 + t + s["n"]] for t in range(-r2, r2 + 1))
    i, j = np.unravel_index(int(np.argmax(smoothed)), smoothed.shape)

    def offset(a: float, b: float, c: float) -> float:
        d = a - 2 * b + c
        return 0.0 if d == 0 else min(max(0.5 * (a - c) / d, -0.5), 0.5)

    n = h["n"]
    fi = i + offset(smoothed[(i - 1) % n, j], smoothed[i, j], smoothed[(i + 1) % n, j])
    fj = j + (
        offset(smoothed[i, j - 1], smoothed[i, j], smoothed[i, j + 1])
        if 0 < j < s["n"] - 1
        else 0.0
    )
    step = (h["hi"] - h["lo"]) / (n - 1)
    return float(wrap(np.array(h["lo"] + fi * step))), s["lo"] + fj * (s["hi"] - s["lo"]) / (
        s["n"] - 1
    )


async def test_up_record_and_replay_a_space_damn_does_not_know(tmp_path: Path) -> None:
    want_heading, want_speed = expected_helm()
    async with damn_up(DEPLOYMENT, tmp_path, NS, "--quiet", "--status-every", "0") as up:
        sub = up.bus.subscribe(f"damn/{NS}/cmd/helm", Command, delivery="latest")
        loop = asyncio.get_running_loop()
        end = loop.time() + 60
        cmd: Command | None = None
        while loop.time() < end:  # both behaviors counted: the command settles
            got = sub.drain()
            if got:
                cmd = got[-1][1]
                if abs(cmd.values["heading"] - want_heading) < 1e-6:
                    break
            await asyncio.sleep(0.05)
        assert cmd is not None, up.log_path.read_text()[-3000:]
        assert set(cmd.values) == {"heading", "speed"}
        assert cmd.values["heading"] == pytest.approx(want_heading, abs=1e-6)
        assert cmd.values["speed"] == pytest.approx(want_speed, abs=1e-6)
        assert want_heading < 0.2  # the shoal at 0.3 rad pushes the boat off its bearing 0.2
        rec = tmp_path / "helm.mcap"
        recorded = await asyncio.to_thread(
            damn,
            "--ns",
            NS,
            "record",
            f"damn/{NS}/**",
            "-o",
            str(rec),
            "--duration",
            "3",
            env=up.env,
        )
        assert recorded.returncode == 0, recorded.stderr
        lines = (recorded.stdout + recorded.stderr).splitlines()
        stats = json.loads(next(x for x in reversed(lines) if x.startswith("{")))
        assert stats["types"]["Votes"] > 0
        assert stats["types"]["Command"] > 0
    # The replay runs where the package is importable: its project folder.
    replay = damn("replay", str(rec), "--rearbitrate", "--json", cwd=PLUGIN)
    assert replay.returncode == 0, replay.stderr
    result = json.loads(replay.stdout)
    assert result["exact"] is True, result
    (group,) = result["groups"]
    assert group["name"] == "helm"
    assert group["core"] == "HelmCore"
    assert group["config_source"] == "the reports (core and config)"
    out = group["outputs"]["cmd/helm"]
    assert out["compared"] >= 20
    assert out["identical"] == out["compared"]
    assert group["reports_identical"] == group["reports_compared"] == out["compared"]
    # A what-if over the new space decides otherwise: without the shoal, the bearing.
    what_if = damn(
        "replay", str(rec), "--rearbitrate", "--json", "--set", "helm.weights.shoal=0", cwd=PLUGIN
    )
    assert what_if.returncode == 0, what_if.stderr
    changed = json.loads(what_if.stdout)["groups"][0]["outputs"]["cmd/helm"]
    assert changed["changed"] == changed["compared"]
    # Where the package cannot be imported, the replay says so and re-decides nothing.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    elsewhere = damn("replay", str(rec), "--rearbitrate", cwd=tmp_path, env=env)
    assert elsewhere.returncode == 1
    assert (
        "its core damn_boat.helm:HelmCore cannot be loaded here"
        in elsewhere.stdout + elsewhere.stderr
    )
