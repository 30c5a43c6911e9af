"""Deployment files: bad ones are refused before anything starts, naming the field."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

from damn.deploy import DeploymentError, check_wiring, load_deployment, parse_deployment, validate

ROOT = Path(__file__).resolve().parent.parent

BASE = """
name = "t"
namespace = "t"
[[process]]
name = "arb"
entry = "damn.arbiter:ArbiterNode"
params = { kind = "turn" }
[[process]]
name = "b1"
entry = "behaviors.scripted:Bump"
params = { desired = 0.04 }
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "d.toml"
    p.write_text(text)
    return p


def test_good_file_validates(tmp_path: Path) -> None:
    dep = validate(write(tmp_path, BASE.replace('name = "arb"', 'name = "turn"')))
    assert [p.name for p in dep.process] == ["turn", "b1"]
    assert dep.hub is not None
    assert dep.hub.host == "localhost"


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (("params = { desired = 0.04 }", 'restart = "sometimes"'), "process[1] ('b1').restart"),
        (('name = "b1"', 'name = "arb"'), "process[1].name: duplicate name 'arb'"),
        (('name = "b1"', 'name = "b 1"'), "process[1] ('b 1').name"),
        (
            ('entry = "behaviors.scripted:Bump"', 'entry = "behaviors.scripted"'),
            "process[1] ('b1').entry",
        ),
        (('namespace = "t"', "namespace = 3"), "namespace"),
        (
            ('namespace = "t"', 'namespace = "t"\nbogus = 1'),
            "bogus: Extra inputs are not permitted",
        ),
        (
            ("params = { desired = 0.04 }", 'host = "rover"'),
            "process[1].host: unknown host 'rover'",
        ),
        (
            ('name = "b1"', 'name = "router"'),
            "process[1].name: 'router' is reserved for the host's Zenoh router",
        ),
        (
            ('namespace = "t"', 'namespace = "t"\n[hosts.localhost]\nrouter_port = 70000'),
            "hosts.localhost.router_port",
        ),
    ],
)
def test_schema_errors_name_the_field(tmp_path: Path, change: tuple[str, str], needle: str) -> None:
    text = BASE.replace(*change)
    assert text != BASE
    with pytest.raises(DeploymentError) as e:
        load_deployment(write(tmp_path, text))
    assert needle in str(e.value), str(e.value)


def test_wrong_type_names_field_and_value(tmp_path: Path) -> None:
    text = BASE + '[zenoh]\nlease_s = "long"\n'
    with pytest.raises(DeploymentError) as e:
        load_deployment(write(tmp_path, text))
    assert "zenoh.lease_s" in str(e.value)
    assert "'long'" in str(e.value)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DeploymentError, match="not valid TOML"):
        load_deployment(write(tmp_path, "name = "))
    with pytest.raises(DeploymentError, match="no such file"):
        load_deployment(tmp_path / "nope.toml")


def test_wiring_missing_arbiter(tmp_path: Path) -> None:
    dep = load_deployment(write(tmp_path, BASE))  # the arbiter process is named "arb", not "turn"
    problems = check_wiring(dep)
    assert any("votes for arbiter 'turn', which no process runs" in p for p in problems), problems


def test_wiring_space_mismatch_and_bad_params(tmp_path: Path) -> None:
    text = BASE.replace('name = "arb"', 'name = "turn"').replace(
        "params = { desired = 0.04 }", "params = { desired = 0.04, bins = 101 }"
    )
    text += (
        '[[process]]\nname = "b2"\nentry = "behaviors.scripted:Bump"\nparams = { no_such = 1 }\n'
    )
    problems = check_wiring(load_deployment(write(tmp_path, text)))
    assert any("n=101" in p and "n=51" in p for p in problems), problems
    assert any("('b2')" in p and "no_such" in p for p in problems), problems


def test_wiring_weight_tables_and_exclusive_groups(tmp_path: Path) -> None:
    text = (
        BASE.replace('name = "arb"', 'name = "turn"')
        + """
[modes]
initial = "a"
exclusive = [["b1", "ghost"]]
[modes.table.a.turn]
b1 = 1.0
nobody = 0.5
[modes.table.a.steer]
b1 = 1.0
"""
    )
    dep = parse_deployment(__import__("tomllib").loads(text))
    assert dep.process[-1].name == "modes"  # a mode manager is added for [modes]
    problems = check_wiring(dep)
    assert any("unknown behavior 'nobody'" in p for p in problems), problems
    assert any("unknown arbiter 'steer'" in p for p in problems), problems
    assert any("exclusive[0]: unknown behavior 'ghost'" in p for p in problems), problems


def test_modes_schema_errors(tmp_path: Path) -> None:
    text = BASE + '[modes]\ninitial = "x"\n[modes.table.a.turn]\nb1 = 1.0\n'
    with pytest.raises(DeploymentError, match="initial mode 'x' has no table"):
        load_deployment(write(tmp_path, text))


def test_bundled_deployments_check() -> None:
    for path in sorted((ROOT / "deployments").glob("*.toml")):
        validate(path)


@pytest.mark.integration  # runs `damn` as a child process
def test_damn_check_cli_refuses_with_field(tmp_path: Path) -> None:
    bad = write(tmp_path, BASE.replace("params = { desired = 0.04 }", "restart = 7"))
    r = subprocess.run(
        [sys.executable, "-m", "damn", "check", str(bad)], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 2
    assert "process[1] ('b1').restart" in r.stderr
    assert "Traceback" not in r.stderr
    good = ROOT / "deployments" / "demo.toml"
    r = subprocess.run(
        [sys.executable, "-m", "damn", "check", str(good)], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    assert "ok" in r.stdout


@pytest.mark.parametrize("value", ["nan", "inf", "-0.5"])
def test_weights_must_be_finite_and_nonnegative(tmp_path: Path, value: str) -> None:
    arb = f'params = {{ kind = "turn", turn = {{ weights = {{ b1 = {value} }} }} }}'
    text = BASE.replace('name = "arb"', 'name = "turn"').replace('params = { kind = "turn" }', arb)
    with pytest.raises(DeploymentError) as e:
        validate(write(tmp_path, text))
    assert "weights.b1" in str(e.value), str(e.value)
    assert "process[0] ('turn')" in str(e.value), str(e.value)
    modes = (
        BASE.replace('name = "arb"', 'name = "turn"')
        + f'[modes]\ninitial = "m"\n[modes.table.m.turn]\nb1 = {value}\n'
    )
    with pytest.raises(DeploymentError) as e:
        validate(write(tmp_path, modes))
    assert "table.m.turn.b1" in str(e.value), str(e.value)


def test_default_weight_must_be_finite(tmp_path: Path) -> None:
    arb = 'params = { kind = "turn", turn = { default_weight = inf } }'
    text = BASE.replace('name = "arb"', 'name = "turn"').replace('params = { kind = "turn" }', arb)
    with pytest.raises(DeploymentError) as e:
        validate(write(tmp_path, text))
    assert "default_weight" in str(e.value)


def test_wiring_bridge_without_a_command_publisher(tmp_path: Path) -> None:
    bridge = '[[process]]\nname = "bridge"\nentry = "bridges.vehicle:VehicleBridge"\nparams = { driver = "sim" }\n'
    text = BASE.replace('name = "arb"', 'name = "turn"') + bridge
    problems = check_wiring(load_deployment(write(tmp_path, text)))
    assert problems == [
        "'bridge' reads cmd/drive, which no process publishes (commands: ['cmd/turn'])"
    ], problems
    drive = text.replace('params = { kind = "turn" }', 'params = { kind = "drive" }')
    assert check_wiring(load_deployment(write(tmp_path, drive))) == []


STEER = """
from damn import TurnBehavior, bump

class Steer(TurnBehavior):
    def vote(self, inputs):
        return bump(self.space, 0.05, 0.03)
"""


@pytest.mark.integration  # runs `damn` as a child process
@pytest.mark.parametrize("inside", [True, False])
def test_relative_file_entries_resolve_against_the_project_not_the_cwd(
    tmp_path: Path, inside: bool
) -> None:
    project = tmp_path / "copy"
    (project / "mine").mkdir(parents=True)
    (project / "mine" / "steer.py").write_text(STEER)
    folder = project / "deployments" if inside else project
    folder.mkdir(exist_ok=True)
    path = folder / "r.toml"
    path.write_text(
        'name = "r"\nnamespace = "r"\n'
        '[[process]]\nname = "turn"\nentry = "damn.arbiters:ArbiterNode"\n'
        '[[process]]\nname = "steer"\nentry = "mine/steer.py:Steer"\n'
    )
    r = subprocess.run(  # from the repository's root, not the copy's
        [sys.executable, "-m", "damn", "check", str(path)], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    from damn.deploy import project_root

    assert project_root(path) == project.resolve()


@pytest.mark.integration  # runs `damn` as a child process
def test_doctor_finds_settings_that_contradict_each_other(tmp_path: Path) -> None:
    text = """
name = "doc"
namespace = "doc"
[zenoh]
lease_s = 2.0
[[process]]
name = "drive"
entry = "damn.arbiters:ArbiterNode"
params = { kind = "drive", rate_hz = 10 }
[[process]]
name = "bridge"
entry = "bridges.vehicle:VehicleBridge"
params = { driver = "sim", deadline_s = 0.1 }
[[process]]
name = "b1"
entry = "behaviors.scripted:Bump"
params = { rate_hz = 10, ttl_s = 0.05 }
"""
    path = write(tmp_path, text)
    r = subprocess.run(
        [sys.executable, "-m", "damn", "doctor", str(path), "--offline"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr  # warnings, not failures
    assert "b1: ttl_s 0.05 s is not longer than its period 0.1 s" in r.stdout, r.stdout
    assert "bridge: deadline_s 0.1 s is shorter than two cycles of drive" in r.stdout
    assert "the Zenoh lease (2 s) is longer than its deadline (0.1 s)" in r.stdout
    good = text.replace("deadline_s = 0.1", "deadline_s = 0.5").replace(
        "ttl_s = 0.05", "ttl_s = 1.0"
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "damn",
            "doctor",
            str(write(tmp_path, good.replace("lease_s = 2.0", "lease_s = 0.4"))),
            "--offline",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout
    assert "no contradicting settings" in r.stdout, r.stdout


def test_check_warns_of_a_behavior_that_never_counts(tmp_path: Path) -> None:
    """Weight 0 in every mode (and no default weight): a warning, not a failure."""
    b2 = '[[process]]\nname = "b2"\nentry = "behaviors.scripted:Bump"\nparams = { desired = 0.0 }\n'
    base = BASE.replace('name = "arb"', 'name = "turn"') + b2

    def warnings(text: str) -> str:
        out = io.StringIO()
        validate(write(tmp_path, text), warn=out)
        return out.getvalue()

    modes = '[modes]\ninitial = "m"\n{}[modes.table.m.turn]\nb1 = 1.0\n[modes.table.n.turn]\nb1 = 0.5\n{}'
    said = warnings(base + modes.format("", ""))
    assert "behavior 'b2' has weight 0 in every mode (arbiter 'turn'" in said, said
    assert "'b1'" not in said
    assert warnings(base + modes.format("default_weight = 0.3\n", "")) == ""
    assert warnings(base + modes.format("", "b2 = 0.2\n")) == ""
    # Without modes: the arbiter's own table (a table naming b1 only: default 0).
    table = 'params = { kind = "turn", turn = { weights = { b1 = 1.0 } } }'
    said = warnings(base.replace('params = { kind = "turn" }', table))
    assert "behavior 'b2' has weight 0 in arbiter 'turn'" in said, said
    assert warnings(base) == ""  # no table at all: every behavior weighs 1
