"""`damn up --reload`'s view of a behavior's code (damn.deploy.reload): which files
each entry runs, which behaviors a changed file affects, and the entry checker that
refuses a broken module before anything starts (damn.deploy.entrycheck)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from damn.deploy.entrycheck import check_entry
from damn.deploy.reload import affected, code_of, stamp


def project(tmp: Path) -> Path:
    pkg = tmp / "behaviors"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "seek_goal.py").write_text("import math\nfrom damn import bump\nclass SeekGoal: ...\n")
    (pkg / "avoid.py").write_text("from behaviors.seek_goal import SeekGoal\nclass Avoid: ...\n")
    (pkg / "regard.py").write_text("from .seek_goal import SeekGoal\nclass Look: ...\n")
    (pkg / "speed.py").write_text("import behaviors.avoid\nclass Cruise: ...\n")
    (pkg / "teleop.py").write_text("class Teleop: ...\n")
    return tmp


@pytest.mark.unit
def test_a_behaviors_code_is_its_module_and_the_project_modules_it_imports(
    tmp_path: Path,
) -> None:
    root = project(tmp_path)
    b = root / "behaviors"
    assert code_of("behaviors.teleop:Teleop", root) == {b / "teleop.py", b / "__init__.py"}
    assert code_of("behaviors.regard:Look", root) == {
        b / "regard.py",
        b / "seek_goal.py",
        b / "__init__.py",
    }  # a relative import; damn (installed) is not the project's
    assert code_of("behaviors.speed:Cruise", root) == {  # transitively
        b / "speed.py",
        b / "avoid.py",
        b / "seek_goal.py",
        b / "__init__.py",
    }
    assert code_of("behaviors/teleop.py:Teleop", root) == {b / "teleop.py"}
    assert code_of("behaviors.gone:X", root) == set()


@pytest.mark.unit
def test_only_the_behaviors_whose_code_changed_are_reloaded(tmp_path: Path) -> None:
    root = project(tmp_path)
    b = root / "behaviors"
    entries = {
        "seek_goal": "behaviors.seek_goal:SeekGoal",
        "avoid": "behaviors.avoid:Avoid",
        "look": "behaviors.regard:Look",
        "cruise": "behaviors.speed:Cruise",
        "teleop": "behaviors.teleop:Teleop",
    }
    code = {name: code_of(e, root) for name, e in entries.items()}
    assert affected(code, {b / "seek_goal.py"}) == ["avoid", "cruise", "look", "seek_goal"]
    assert affected(code, {b / "teleop.py"}) == ["teleop"]
    assert affected(code, {b / "avoid.py"}) == ["avoid", "cruise"]
    assert affected(code, {root / "elsewhere.py"}) == []


@pytest.mark.unit
def test_a_file_replaced_by_an_editor_gets_a_new_stamp(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("x = 1\n")
    before = stamp(f)
    swp = tmp_path / ".m.py.swp"
    swp.write_text("x = 2\n")
    os.replace(swp, f)
    assert stamp(f) != before
    f.unlink()
    assert stamp(f) != before


@pytest.mark.integration
async def test_the_checker_refuses_a_module_that_does_not_compile(tmp_path: Path) -> None:
    root = project(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), *sys.path])}
    assert await check_entry("behaviors.teleop:Teleop", root, env) is None
    (root / "behaviors" / "seek_goal.py").write_text("def broken(:\n")
    why = await check_entry("behaviors.avoid:Avoid", root, env)  # imports the broken one
    assert why is not None
    assert why.startswith("behaviors.avoid:Avoid: SyntaxError"), why
    why = await check_entry("behaviors.teleop:Nope", root, env)
    assert why is not None
    assert "no attribute 'Nope'" in why
