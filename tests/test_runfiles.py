"""Run files (damn.deploy.runfiles): what `damn up` leaves for local commands, read back."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from damn.deploy.links import HostLinks
from damn.deploy.runfiles import read_run_file, run_dir, running_namespaces, write_run_file
from damn.deploy.spec import parse_deployment

pytestmark = pytest.mark.unit

DEP = {
    "name": "rf",
    "namespace": "rf",
    "hosts": {"base": {"address": "127.0.0.1"}},
    "hub": {"host": "base", "port": 7451},
    "process": [{"name": "b1", "entry": "behaviors.scripted:Bump", "host": "base"}],
}


@pytest.fixture
def runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("DAMN_RUN_DIR", str(tmp_path / "run"))
    return tmp_path / "run"


def test_a_run_file_round_trips(runs: Path) -> None:
    links = HostLinks(parse_deployment(DEP), "base")
    links.router_settings(runs)
    assert run_dir() == runs
    path = write_run_file(links, "deployments/rf.toml")
    assert path == runs / "rf.json"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # it may hold credentials
    info = read_run_file("rf")
    assert info is not None
    assert info["namespace"] == "rf"
    assert info["host"] == "base"
    assert info["pid"] == os.getpid()
    assert info["deployment"] == "deployments/rf.toml"
    assert info["hub"] == info["router"] == "tcp/127.0.0.1:7451"
    assert info["settings"] == json.loads(links.child_settings("cli@base").to_env())
    assert running_namespaces() == ["rf"]
    write_run_file(links, "again.toml")  # a second `damn up` replaces it
    again = read_run_file("rf")
    assert again is not None
    assert again["deployment"] == "again.toml"


def test_a_dead_or_broken_run_file_is_no_run_file(runs: Path) -> None:
    assert read_run_file("rf") is None
    assert running_namespaces() == []
    runs.mkdir()
    (runs / "gone.json").write_text(json.dumps({"pid": 2**22 + 7}))  # above pid_max
    (runs / "junk.json").write_text("not json")
    (runs / "list.json").write_text("[1, 2]")
    (runs / "nopid.json").write_text("{}")
    for ns in ("gone", "junk", "list", "nopid"):
        assert read_run_file(ns) is None, ns
    assert running_namespaces() == []
