"""``damn up --reload``: hot-swap the behaviors whose code changed (layer 6).

Each behavior's code is its entry module and, transitively, the project modules it
imports (read from the source with :mod:`ast`, never imported here); a module of
an installed package (``damn`` itself) is not watched. Every 0.5 s the watcher
compares those files' stamps (modification time, inode, size), so editors that
save by replacing the file are seen as well as in-place writes. Only the
behaviors whose code includes a changed file are swapped: editing
``behaviors/seek_goal.py`` swaps ``seek_goal`` and the behaviors whose modules
import it, and leaves the others running.

Before any replacement starts, each affected entry is imported in a checker
process (:mod:`damn.deploy.entrycheck`); if one fails (a file saved with a syntax
error), the whole reload is refused and nothing is displaced. The swaps then use
the supervisor's atomic swap, a few at a time.
"""

from __future__ import annotations

import ast
import asyncio
import importlib.util
import os
from pathlib import Path

from damn.control import Swap, Swapped
from damn.deploy.supervisor import Supervisor

Stamp = tuple[int, int, int]  # (mtime ns, inode, size); (0, 0, -1): missing
MISSING: Stamp = (0, 0, -1)
PARALLEL_SWAPS = 3  # at once: each replacement's start-up takes a core for a moment


def entry_file(entry: str, root: Path | None) -> tuple[Path, Path] | None:
    """The file of the module named by ``entry`` and the directory its imports are
    resolved from (the project root), without importing it; None if not found."""
    target = entry.rpartition(":")[0]
    base = root if root is not None else Path(os.getcwd())
    if target.endswith(".py"):
        p = Path(target)
        p = p if p.is_absolute() else base / p
        return (p, base) if p.is_file() else None
    found = module_file(target, base)
    if found is not None:
        return found, base
    try:
        spec = importlib.util.find_spec(target)
    except (ImportError, ValueError):
        spec = None
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        return None
    origin = Path(spec.origin)
    top = origin.parents[target.count(".") + (origin.name == "__init__.py")]
    return origin, top


def module_file(name: str, base: Path) -> Path | None:
    """The source file of module ``name`` under ``base`` (``a.b``: ``a/b.py`` or
    ``a/b/__init__.py``), None if there is none."""
    if not name:
        return None
    p = base.joinpath(*name.split("."))
    for candidate in (p.with_suffix(".py"), p / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def imports_of(path: Path, base: Path) -> set[Path]:
    """The files under ``base`` that ``path`` imports directly (a package's
    ``__init__.py`` too); a file that does not parse imports nothing."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (OSError, SyntaxError, ValueError):
        return set()
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package holding ``path``
                pkg = path.parent
                for _ in range(node.level - 1):
                    pkg = pkg.parent
                try:
                    prefix = ".".join(pkg.relative_to(base).parts)
                except ValueError:
                    continue
                module = ".".join(x for x in (prefix, node.module or "") if x)
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" if module else alias.name for alias in node.names)
    return {f for name in names for f in modules_run(name, base)}


def modules_run(name: str, base: Path) -> set[Path]:
    """The files under ``base`` that importing ``name`` runs: ``a.b`` runs
    ``a/__init__.py`` too."""
    parts = name.split(".")
    found = (module_file(".".join(parts[:i]), base) for i in range(1, len(parts) + 1))
    return {f for f in found if f is not None}


def code_of(entry: str, root: Path | None) -> set[Path]:
    """Every project file ``entry`` runs when imported: its module and, transitively,
    the modules under the project root that it imports."""
    found = entry_file(entry, root)
    if found is None:
        return set()
    first, base = found
    target = entry.rpartition(":")[0]
    seen: set[Path] = set()
    todo = [first, *(() if target.endswith(".py") else modules_run(target, base))]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        todo.extend(imports_of(p, base) - seen)
    return seen


def stamp(path: Path) -> Stamp:
    """What tells a file's versions apart (:data:`MISSING` if it is gone)."""
    try:
        st = path.stat()
    except OSError:
        return MISSING
    return (st.st_mtime_ns, st.st_ino, st.st_size)


def affected(code: dict[str, set[Path]], changed: set[Path]) -> list[str]:
    """The processes (sorted) whose code includes a changed file."""
    return sorted(name for name, files in code.items() if files & changed)


class Reloader:
    """Watches the behaviors' code and swaps those whose code changed."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.code: dict[str, set[Path]] = {}
        self.stamps: dict[Path, Stamp] = {}
        for name, child in sup.children.items():
            if child.role == "behavior":
                self.learn(name)

    def learn(self, name: str) -> None:
        """(Re)read which files make ``name``'s code; stamp the new ones."""
        self.code[name] = code_of(self.sup.children[name].spec.entry, self.sup.root)
        for f in self.code[name]:
            self.stamps.setdefault(f, stamp(f))

    def changes(self) -> set[Path]:
        """The watched files whose stamp changed since the last call."""
        changed = set()
        for f, old in self.stamps.items():
            now = stamp(f)
            if now != old:
                self.stamps[f] = now
                changed.add(f)
        return changed

    async def reload(self, changed: set[Path]) -> None:
        """Check every affected behavior's entry, then (all good) swap them."""
        names = affected(self.code, changed)
        if not names:
            return
        sup = self.sup
        files = ", ".join(sorted(f.name for f in changed))
        sup.say(f"{files} changed: checking {', '.join(names)}")
        swapper = sup.swapper
        problems = await asyncio.gather(
            *(swapper.check(sup.children[n].spec) for n in names if n in sup.children)
        )
        broken = sorted({p for p in problems if p is not None})
        if broken:
            sup.say(f"reload refused, nothing swapped: {'; '.join(broken)}")
            return
        gate = asyncio.Semaphore(PARALLEL_SWAPS)

        async def one(name: str) -> None:
            async with gate:
                result = await swapper.swap(Swap(name=name), checked=True)
            sup.say(
                f"{name} reloaded (pid {result.pid})"
                if isinstance(result, Swapped)
                else f"reload of {name}: {result.error}"
            )
            self.learn(name)

        await asyncio.gather(*(one(n) for n in names))


async def watch_and_swap(sup: Supervisor, interval: float = 0.5) -> None:
    """Forever: swap the behaviors whose code changed (see the module)."""
    reloader = Reloader(sup)
    while True:
        await asyncio.sleep(interval)
        changed = reloader.changes()
        if changed:
            await reloader.reload(changed)
