"""Check that a process's entry imports, in a process of its own (layer 6).

A swap (and ``damn up --reload``) asks this before it starts any replacement:
importing the entry in the supervisor itself would run user code in it, and would
see a stale module where one is cached in ``sys.modules`` (so a file saved with a
syntax error was not refused, and its replacement was started). The checker is
``python -m damn.deploy.entrycheck ENTRY [BASE]`` in the child's environment and
working directory; it exits 0 if the entry loads, else 1 with one line on stdout:
``ENTRY: SyntaxError: ...``.
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

CHECK_S = 30.0  # s: an import taking longer is refused


async def check_entry(entry: str, base: Path | None, env: dict[str, str]) -> str | None:
    """None if ``entry`` loads in a fresh interpreter with ``env`` (from ``base``), else
    why not (one line)."""
    args = [sys.executable, "-m", "damn.deploy.entrycheck", entry]
    if base is not None:
        args.append(str(base))
    proc = await asyncio.create_subprocess_exec(
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
        env=env,
        cwd=base,
        start_new_session=True,
    )
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), CHECK_S)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        return f"{entry}: importing it took over {CHECK_S:g}s"
    except BaseException:  # cancelled: never leave the checker behind
        proc.kill()
        await proc.wait()
        raise
    if proc.returncode == 0:
        return None
    lines = out.decode(errors="replace").strip().splitlines()
    return lines[-1] if lines else f"{entry}: the checker exited with {proc.returncode}"


def main(argv: list[str]) -> int:
    """Load ``argv[0]`` (relative files from ``argv[1]``); print why not and return 1."""
    from damn.node import load_entry

    entry = argv[0]
    base = Path(argv[1]) if len(argv) > 1 else None
    try:
        load_entry(entry, base)
    except BaseException as e:  # any failure of user code at import: one line
        text = " ".join(str(e).split())
        print(f"{entry}: {type(e).__name__}: {text}", flush=True)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
