"""The layering rule of damn/__init__.py, checked: a module imports only from layers below."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import damn

SRC = Path(damn.__file__).resolve().parent

# Layer of every top-level module or package (package-relative name); a package's
# submodules share its layer. A module may import modules of its own layer or below,
# never above. damn/__init__.py's docstring lists the same table.
LAYERS: dict[str, int] = {
    "kinds": 1,
    "arcs": 1,
    "spaces": 1,
    "fusion": 1,
    "geometry": 1,
    "camera": 1,
    "figure3": 1,
    "extras": 1,
    "version": 1,
    "scenarios": 1,
    "wire": 2,
    "messages": 2,
    "control": 2,
    "topics": 2,
    "wiring": 2,
    "settings": 3,
    "transport": 3,
    "clock": 4,
    "bus": 4,
    "node": 4,
    "group": 4,
    "behavior": 5,
    "arbiters": 5,
    "arbiter": 5,
    "modes": 5,
    "gate": 5,
    "bridge": 5,
    "pantilt": 5,
    "sim": 5,
    "deploy": 6,
    "demo": 6,
    "figure4": 6,
    "figure5": 6,
    "record": 6,
    "operator": 6,
    "testing": 6,
    "cli": 6,
    "__main__": 6,
    "__init__": 7,  # re-exports the public API of every layer
}


def layer_of(dotted: str) -> int:
    """The layer of a package-relative module name (a submodule: its package's)."""
    top = dotted.split(".", 1)[0] or "__init__"
    return LAYERS[top]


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
    missing = sorted({m.split(".", 1)[0] for m in modules()} - set(LAYERS))
    assert missing == [], (
        f"add these modules to LAYERS (and to damn/__init__.py's docstring): {missing}"
    )


def test_the_package_docstring_lists_the_same_layers() -> None:
    doc = damn.__doc__ or ""
    listed: dict[str, int] = {}
    for n, names in re.findall(r"^(\d)\. (.+?) —", doc, flags=re.M):
        for name in re.findall(r"``([a-z_0-9]+)``", names):
            listed[name] = int(n)
    expected = {k: v for k, v in LAYERS.items() if k not in ("__init__", "__main__")}
    assert listed == expected


def test_no_module_imports_from_a_higher_layer() -> None:
    problems = []
    for name, path in modules().items():
        for target in imported(path):
            if not target.startswith("damn.") and target != "damn":
                continue
            dotted = target.removeprefix("damn").lstrip(".") or "__init__"
            if layer_of(dotted) > layer_of(name):
                problems.append(
                    f"{name} (layer {layer_of(name)}) imports {target} (layer {layer_of(dotted)})"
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
    # `import damn` is lazy (PEP 562): dir() lists every name, loaded or not
    helpers = {"annotations", "importlib", "TYPE_CHECKING", "Any"}
    public = {n for n in dir(damn) if not n.startswith("_")} - helpers
    submodules = {n for n in public if isinstance(getattr(damn, n), type(damn))}
    assert public - submodules == set(damn.__all__) - {"__version__"}
