"""The layering rule of damn/__init__.py, checked: a module imports only from layers below."""

from __future__ import annotations

import ast
from pathlib import Path

import damn

SRC = Path(damn.__file__).resolve().parent

# Layer of every module (package-relative dotted name). A module may import
# modules of its own layer or below, never above.
LAYERS: dict[str, int] = {
    "spaces": 1,
    "fusion": 1,
    "figure3": 1,
    "geometry": 1,
    "messages": 2,
    "topics": 2,
    "wiring": 2,
    "settings": 3,
    "transport": 3,
    "transport.base": 3,
    "transport.memory": 3,
    "transport.zenoh_session": 3,
    "clock": 4,
    "bus": 4,
    "node": 4,
    "behavior": 5,
    "arbiter": 5,
    "arbiters": 5,
    "arbiters.store": 5,
    "arbiters.core": 5,
    "arbiters.steer": 5,
    "arbiters.node": 5,
    "arbiters.joint": 5,
    "modes": 5,
    "bridge": 5,
    "gate": 5,
    "sim": 5,
    "sim.world": 5,
    "sim.render": 5,
    "sim.node": 5,
    "sim.scenario": 5,
    "sim.generate": 5,
    "deploy": 6,
    "deploy.spec": 6,
    "deploy.check": 6,
    "deploy.supervisor": 6,
    "deploy.reload": 6,
    "demo": 6,
    "navbench": 6,
    "record": 6,
    "cli": 6,
    "cli.__main__": 6,
    "cli.common": 6,
    "cli.mission": 6,
    "cli.deploy": 6,
    "cli.bus": 6,
    "__main__": 6,
    "__init__": 7,  # re-exports the public API of every layer
    "scenarios": 1,
    "version": 1,
}


def modules() -> dict[str, Path]:
    out = {}
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_every_module_has_a_layer() -> None:
    missing = sorted(set(modules()) - set(LAYERS))
    assert missing == [], (
        f"add these modules to LAYERS (and to damn/__init__.py's docstring): {missing}"
    )


def test_no_module_imports_from_a_higher_layer() -> None:
    problems = []
    for name, path in modules().items():
        for target in imported(path):
            if not target.startswith("damn.") and target != "damn":
                continue
            dotted = target.removeprefix("damn").lstrip(".") or "__init__"
            while dotted not in LAYERS and "." in dotted:
                dotted = dotted.rsplit(".", 1)[0]
            if LAYERS.get(dotted, 0) > LAYERS[name]:
                problems.append(
                    f"{name} (layer {LAYERS[name]}) imports {target} (layer {LAYERS[dotted]})"
                )
    assert problems == []


def test_only_the_adapter_imports_zenoh() -> None:
    users = [
        n
        for n, p in modules().items()
        if any(t == "zenoh" or t.startswith("zenoh.") for t in imported(p))
    ]
    assert users == ["transport.zenoh_session"]


def test_public_api_is_exact_and_sorted() -> None:
    def isort_key(s: str) -> tuple[int, str]:  # constants, then classes, then the rest
        return (0 if s.isupper() else 1 if s[0].isupper() else 2, s)

    assert damn.__all__ == sorted(damn.__all__, key=isort_key)
    assert len(set(damn.__all__)) == len(damn.__all__)
    for name in damn.__all__:
        assert hasattr(damn, name), name
    public = {n for n in vars(damn) if not n.startswith("_")} - {"annotations"}
    submodules = {n for n in public if isinstance(getattr(damn, n), type(damn))}
    assert public - submodules == set(damn.__all__) - {"__version__"}
