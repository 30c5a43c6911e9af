"""``damn up --reload``: hot-swap a behavior when its source changes (layer 6).

Polls the directories that hold each process's entry module (every 0.5 s,
modification times of ``*.py``), so editors that save by replacing the file
are seen as well as in-place writes. A changed behavior is replaced with the
supervisor's atomic swap: the new process must be counted by an arbiter before
the old one is retired, so a file saved with a syntax error leaves the old one
running.
"""

from __future__ import annotations

import asyncio
import importlib.util
from pathlib import Path

from damn.control import Swap, Swapped
from damn.deploy.supervisor import Supervisor


def source_dir(entry: str, root: Path | None) -> Path | None:
    """The directory holding the module named by ``entry`` (without importing it)."""
    target = entry.rpartition(":")[0]
    if target.endswith(".py"):
        p = Path(target)
        return (p if p.is_absolute() or root is None else root / p).parent
    try:
        spec = importlib.util.find_spec(target)
    except (ImportError, ValueError):
        spec = None
    if spec is None or spec.origin is None:
        if root is not None:
            candidate = root / Path(*target.split(".")).with_suffix(".py")
            return candidate.parent if candidate.exists() else None
        return None
    return Path(spec.origin).parent


def snapshot(directory: Path) -> dict[Path, int]:
    """``{file: mtime_ns}`` of the Python files directly in ``directory``."""
    out: dict[Path, int] = {}
    try:
        for p in directory.glob("*.py"):
            try:
                out[p] = p.stat().st_mtime_ns
            except FileNotFoundError:
                continue  # replaced between listing and stat: seen next poll
    except FileNotFoundError:
        pass
    return out


async def watch_and_swap(sup: Supervisor, interval: float = 0.5) -> None:
    """Forever: swap every behavior whose source directory changed."""
    dirs: dict[str, Path] = {}
    for name, child in sup.children.items():
        if child.role != "behavior":
            continue
        d = source_dir(child.spec.entry, sup.root)
        if d is not None:
            dirs[name] = d
    seen = {d: snapshot(d) for d in set(dirs.values())}
    while True:
        await asyncio.sleep(interval)
        for d in list(seen):
            now = snapshot(d)
            if now == seen[d]:
                continue
            seen[d] = now
            for name, nd in dirs.items():
                if nd == d:
                    sup.say(f"source of {name} changed: swapping")
                    result = await sup.swapper.swap(Swap(name=name))
                    sup.say(
                        f"{name} swapped (pid {result.pid})"
                        if isinstance(result, Swapped)
                        else result.error
                    )
