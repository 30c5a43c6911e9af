"""One recorded demo for the operator's tests, made once per test session.

``damn up deployments/demo.toml`` (every piece a process, real Zenoh on
127.0.0.1, multicast off), recorded from its first moments with
:func:`damn.record.record` on the hub until the turn arbiter has reported
``MIN_CYCLES`` cycles, then shut down. ``tests/test_rearbitrate.py`` and
``tests/test_plot.py`` read the same file; the deployment does not outlive the
recording.
"""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import pytest

from damn.record import RecordStats, record

from .harness import ROOT, damn_up

DEMO = ROOT / "deployments" / "demo.toml"
NS = "demo"
MIN_CYCLES = 200
"""Turn-arbiter cycles the recording holds at least (20 s of simulated time)."""

_MADE: dict[str, Path] = {}


def recorded_demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's recording of the demo (made on first use)."""
    if "path" not in _MADE:
        tmp = tmp_path_factory.mktemp("operator-demo")
        path = tmp / "demo.mcap"
        asyncio.run(_record(tmp, path))
        _MADE["path"] = path
    return _MADE["path"]


async def _record(tmp: Path, path: Path) -> None:
    async with damn_up(DEMO, tmp, NS, "--quiet", "--status-every", "0") as up:
        stats = RecordStats(path=path, keyexpr=f"damn/{NS}/**")
        ready = asyncio.Event()
        task = asyncio.create_task(
            record(
                up.transport,
                f"damn/{NS}/**",
                path,
                duration_s=None,
                max_messages=None,
                stats=stats,
                ready=ready,
            )
        )
        try:
            await asyncio.wait_for(ready.wait(), 10)
            loop = asyncio.get_running_loop()
            end = loop.time() + 180
            while stats.keys.get(f"damn/{NS}/report/turn", 0) < MIN_CYCLES:
                if task.done() or loop.time() > end:
                    raise AssertionError(
                        f"the demo did not report {MIN_CYCLES} turn cycles: {stats.as_dict()}\n"
                        + up.log_path.read_text()[-3000:]
                    )
                await asyncio.sleep(0.05)
        finally:
            task.cancel()  # the recorder finishes the file on cancellation
            with contextlib.suppress(asyncio.CancelledError):
                await task
