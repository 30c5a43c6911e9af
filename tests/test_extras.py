"""Plotting (``damn[viz]``) and recording (``damn[record]``) are extras: without one, what
needs it fails with one line naming the extra, and ``import damn`` needs neither."""

from __future__ import annotations

import importlib
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from damn.extras import EXTRAS, MissingExtraError, extra, require

ROOT = Path(__file__).resolve().parent.parent


def hide(monkeypatch: pytest.MonkeyPatch, package: str) -> None:
    """Make ``package`` (and its submodules, even if already imported) unimportable."""
    for name in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, package, None)


def test_every_extra_is_declared_in_pyproject() -> None:
    """Each extra's packages come from its own optional dependencies (and dev's, so that
    `make setup` installs them), never from the required ones."""
    import importlib.metadata
    import re
    import tomllib

    def names(requirements: list[str]) -> set[str]:
        return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in requirements}

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    optional = project["optional-dependencies"]
    installed = importlib.metadata.packages_distributions()
    for name, packages in EXTRAS.items():
        assert name in optional, f"extra {name!r} is not in pyproject.toml"
        for package in packages:
            dists = {d.lower() for d in installed.get(package, [])}
            assert dists, f"{package} is not installed here (make setup installs every extra)"
            assert dists & names(optional[name]), (package, optional[name])
            assert dists & names(optional["dev"]), (package, "dev")
            assert not dists & names(project["dependencies"]), (package, "a required dependency")


def test_extra_names_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    hide(monkeypatch, "matplotlib")
    with pytest.raises(MissingExtraError) as e, extra("viz", "a picture"):
        import matplotlib  # noqa: F401
    assert str(e.value) == (
        "matplotlib is not installed (needed for a picture): pip install 'damn[viz]'"
    )
    assert (e.value.package, e.value.extra, e.value.name) == ("matplotlib", "viz", "matplotlib")
    with pytest.raises(MissingExtraError, match=r"pip install 'damn\[viz\]'"):
        require("viz")


def test_extra_leaves_other_import_errors_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    hide(monkeypatch, "mcap")
    with pytest.raises(ModuleNotFoundError) as e, extra("viz"):
        import mcap  # noqa: F401  (an extra's package, but not this extra's)
    assert not isinstance(e.value, MissingExtraError)
    with pytest.raises(ModuleNotFoundError) as e, extra("viz"):
        import damn_no_such_module  # type: ignore[import-not-found]  # noqa: F401
    assert not isinstance(e.value, MissingExtraError)
    require("viz")  # matplotlib is there


def _figure3(path: Path) -> None:
    from damn.figure3 import compute_figure3, render_figure3_png

    render_figure3_png(compute_figure3(), path)


def _figure4(path: Path) -> None:
    from damn.figure4 import compute_figure4, render_figure4_png

    render_figure4_png(compute_figure4(), path)


def _figure5(path: Path) -> None:
    from damn.figure5 import compute_figure5, render_figure5_png

    render_figure5_png(compute_figure5(), path)


@pytest.mark.parametrize("render", [_figure3, _figure4, _figure5])
def test_pictures_need_viz(
    render: Callable[[Path], None], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    hide(monkeypatch, "matplotlib")
    with pytest.raises(MissingExtraError, match=r"matplotlib .*pip install 'damn\[viz\]'"):
        render(tmp_path / "f.png")
    assert not (tmp_path / "f.png").exists()


def test_recordings_need_record(monkeypatch: pytest.MonkeyPatch) -> None:
    hide(monkeypatch, "mcap")
    monkeypatch.delitem(sys.modules, "damn.record", raising=False)  # imported again, here
    with pytest.raises(MissingExtraError, match=r"^mcap .*: pip install 'damn\[record\]'$"):
        importlib.import_module("damn.record")


@pytest.mark.parametrize(
    ("package", "argv", "extra_name"),
    [
        ("matplotlib", ["figure3", "--out", "f.png"], "viz"),
        ("matplotlib", ["demo"], "viz"),  # refused before the mission starts
        ("mcap", ["inspect", "x.mcap"], "record"),
        ("mcap", ["record", "damn/**", "-o", "x.mcap"], "record"),
    ],
)
def test_the_command_prints_one_line_naming_the_extra(
    package: str,
    argv: list[str],
    extra_name: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
) -> None:
    from damn.cli import main
    from damn.cli.common import G

    monkeypatch.setattr(G, "settings", G.settings)  # the options set them: restored after
    monkeypatch.setattr(G, "ns", G.ns)
    hide(monkeypatch, package)
    monkeypatch.delitem(sys.modules, "damn.record", raising=False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["damn", "--no-multicast", *argv])
    with pytest.raises(SystemExit) as e:
        main()
    assert e.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert "Traceback" not in err[0], err
    assert err[0].startswith(f"error: {package} is not installed")
    assert err[0].endswith(f"pip install 'damn[{extra_name}]'")
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.integration  # fresh interpreters
def test_import_damn_needs_neither_extra() -> None:
    probe = (
        "import sys, damn, damn.cli, damn.figure3, damn.figure4, damn.figure5; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'mcap'}))"
    )
    r = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    # And with both missing, the library and the command still start.
    hidden = "import sys; sys.modules.update(matplotlib=None, mcap=None); "
    cmd = [sys.executable, "-c", hidden + "from damn.cli import main; main()", "version"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "damn 0.1.0" in r.stdout, r.stderr
