"""Run every shell command of README.md and docs/*.md, and check what its annotation says.

    .venv/bin/python tools/doccheck.py                   # every file, the default stage
    .venv/bin/python tools/doccheck.py docs/tutorial.md  # one file
    .venv/bin/python tools/doccheck.py --stage netns     # only the stage=netns commands
    .venv/bin/python tools/doccheck.py --list            # what would run, nothing run
    .venv/bin/python tools/doccheck.py --all             # the slow commands too

Each Markdown file runs top to bottom in its own scratch copy of the project (a temp dir
with the files git tracks or would add, and a link to the project's .venv; .venv/bin
first on PATH), so the commands can write where they like. The annotations are described
in `tools/docblocks.py`. Deployment sessions (``session=NAME``) get their own run
directory (``DAMN_RUN_DIR``), so a command finds that session's deployment and no other.
Outside a session Zenoh multicast scouting is off (``DAMN_ZENOH``): nothing leaves
loopback. At the end it prints the counts (run, passed, skipped with their reasons,
failed) and its wall time, and exits 1 on any failure or bad annotation.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

if __package__ in (None, ""):  # run as a script: tools/ is the repository's
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools.docblocks import DocError, Step, check_quotes, steps

ROOT = Path(__file__).resolve().parent.parent
STAGES = {"netns": "needs root network namespaces", "peers": "needs the ROS 2 / dora-rs peer venvs"}
READY_TIMEOUT_S = 90.0  # a session's `damn up` until every process runs
DOWN_TIMEOUT_S = 60.0


def default_files(root: Path = ROOT) -> list[Path]:
    """README.md, then docs/*.md (relative to ``root``)."""
    return [Path("README.md"), *sorted(p.relative_to(root) for p in (root / "docs").glob("*.md"))]


def scratch_copy(dest: Path) -> None:
    """The project's tracked (and not ignored new) files in ``dest``; .venv linked."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)  # mtimes kept: make sees .venv up to date
    for venv in ROOT.glob(".venv*"):
        (dest / venv.name).symlink_to(venv)


def base_env(scratch: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{ROOT / '.venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(ROOT / ".venv")
    env["DAMN_RUN_DIR"] = str(scratch / ".run" / "none")
    env["DAMN_ZENOH"] = json.dumps({"multicast_scouting": False})
    env["PYTHONUNBUFFERED"] = "1"
    env["MPLBACKEND"] = "Agg"
    env["COLUMNS"] = "200"  # a wide terminal: rich's tables (damn top) do not elide names
    env.pop("DAMN_NS", None)
    return env


@dataclass
class Session:
    """A deployment the runner started for a group of commands (`damn up` in the
    background, its own run directory)."""

    name: str
    env: dict[str, str]
    proc: subprocess.Popen[bytes] | None = None
    log: Path | None = None

    def output(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log else ""


@dataclass
class Result:
    step: Step
    status: str  # "pass", "fail", "skip"
    detail: str = ""
    seconds: float = 0.0


@dataclass
class FileRun:
    """One Markdown file's steps in one scratch copy."""

    path: Path
    stage: str | None
    scratch: Path
    slow: bool = False
    env: dict[str, str] = field(init=False)
    sessions: dict[str, Session] = field(default_factory=dict)
    background: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.env = base_env(self.scratch)

    def session_env(self, name: str) -> dict[str, str]:
        env = dict(self.env, DAMN_RUN_DIR=str(self.scratch / ".run" / name))
        env.pop("DAMN_ZENOH")  # the run file names the session's router
        return env

    def spawn(self, command: str, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("wb") as out:
            return subprocess.Popen(
                ["bash", "-c", command],
                cwd=self.scratch,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def start_session(self, step: Step, command: str) -> Result:
        name = step.expect.session or "default"
        env = self.session_env(name)
        log = self.scratch / ".doccheck" / f"{name}.log"
        session = Session(name, env, log=log)
        session.proc = self.spawn(command.removesuffix("&").strip(), env, log)
        self.sessions[name] = session
        deadline = time.monotonic() + READY_TIMEOUT_S
        run_dir = Path(env["DAMN_RUN_DIR"])
        while time.monotonic() < deadline:
            if session.proc.poll() is not None:
                return Result(
                    step,
                    "fail",
                    f"`damn up` exited {session.proc.returncode}:\n" + session.output(),
                )
            if run_dir.is_dir() and any(run_dir.glob("*.json")) and self.all_running(env):
                return Result(step, "pass", "session up")
            time.sleep(0.5)
        return Result(step, "fail", "session not up in time:\n" + session.output())

    def all_running(self, env: dict[str, str]) -> bool:
        r = subprocess.run(
            ["damn", "ps", "--json"], cwd=self.scratch, env=env, capture_output=True, timeout=30
        )
        try:
            rows = json.loads(r.stdout)
        except json.JSONDecodeError:
            return False
        return bool(rows) and all(row.get("state") == "running" for row in rows)

    def end_session(self, name: str, *, down: bool) -> str:
        """Wait for the session's `damn up` to end (after ``damn down`` when ``down``);
        end its process group if it does not. Returns a problem, or ''."""
        session = self.sessions.pop(name)
        assert session.proc is not None
        if down:
            subprocess.run(
                ["damn", "down"],
                cwd=self.scratch,
                env=session.env,
                capture_output=True,
                timeout=DOWN_TIMEOUT_S,
            )
        try:
            session.proc.wait(timeout=DOWN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(session.proc.pid, signal.SIGKILL)
            session.proc.wait()
            return f"session {name}: `damn up` still running after `damn down`"
        return ""

    def close(self) -> list[str]:
        problems = [p for name in list(self.sessions) if (p := self.end_session(name, down=True))]
        for proc in self.background:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        return problems

    def do(self, step: Step) -> Result | None:
        """Run one step; None when it belongs to no part of this stage (not counted)."""
        if step.write is not None:
            target = self.scratch / step.write
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(step.text)
            return None
        e = step.expect
        if e.stage != self.stage:
            if self.stage is not None or e.stage is None:
                return None
            reason = f"stage={e.stage}: {STAGES[e.stage]}" + (f" ({e.reason})" if e.reason else "")
            return Result(step, "skip", reason)
        if e.skip:
            return Result(step, "skip", e.reason)
        if e.slow and not self.slow:
            return Result(step, "skip", "slow: a full mission of its own (--all runs it)")
        if e.session and e.up_with and e.session not in self.sessions:
            started = self.start_session(step, e.up_with)
            if started.status == "fail":
                return started
        if e.session and e.up:
            result = self.start_session(step, step.effective)
            if e.end and e.session in self.sessions:
                problem = self.end_session(e.session, down=True)
                if problem and result.status == "pass":
                    return Result(step, "fail", problem)
            return result
        env = self.env
        if e.session:
            if e.session not in self.sessions:
                return Result(step, "fail", f"session {e.session} was not started (no `up`)")
            env = self.sessions[e.session].env
        if e.background:
            log = self.scratch / ".doccheck" / f"bg-{step.line}.log"
            self.background.append(self.spawn(step.effective.removesuffix("&"), env, log))
            return Result(step, "pass", "started in the background")
        result = self.run(step, env)
        deadline = time.monotonic() + e.retry
        while result.status == "fail" and time.monotonic() < deadline:
            time.sleep(1.0)
            result = self.run(step, env)
        if e.session and (e.end or step.effective.startswith("damn down")):
            problem = self.end_session(e.session, down=e.end)
            if problem and result.status == "pass":
                return Result(step, "fail", problem)
        return result

    def run(self, step: Step, env: dict[str, str]) -> Result:
        e = step.expect
        for name in e.writes:
            (self.scratch / name).unlink(missing_ok=True)
        try:
            r = subprocess.run(
                ["bash", "-c", step.effective],
                cwd=self.scratch,
                env=env,
                capture_output=True,
                text=True,
                timeout=e.timeout,
                start_new_session=True,
            )
        except subprocess.TimeoutExpired as ex:
            out = (
                (ex.stdout or b"").decode(errors="replace") if isinstance(ex.stdout, bytes) else ""
            )
            return Result(step, "fail", f"timed out after {e.timeout:g} s\n{out[-2000:]}")
        return Result(step, *verdict(step, r.returncode, r.stdout, r.stderr, self.scratch))


def verdict(step: Step, code: int, stdout: str, stderr: str, cwd: Path) -> tuple[str, str]:
    """("pass", "") or ("fail", what differs, with the output's tail)."""
    e = step.expect
    problems = []
    if code != e.exit:
        problems.append(f"exit {code}, expected {e.exit}")
    problems += [f"output lacks {t!r}" for t in e.contains if t not in stdout + stderr]
    problems += [f"output has {t!r}" for t in e.absent if t in stdout + stderr]
    if e.json:
        try:
            doc = json.loads(stdout)
        except json.JSONDecodeError:
            problems.append("stdout is not JSON")
        else:
            for dotted, want in e.json.items():
                got = lookup(doc, dotted)
                if got != want:
                    problems.append(f"json.{dotted} is {got!r}, expected {want!r}")
    for name in e.writes:
        p = cwd / name
        if not p.is_file() or p.stat().st_size == 0:
            problems.append(f"did not write {name}")
    if not problems:
        return "pass", ""
    tail = (stdout[-1500:] + "\n--- stderr\n" + stderr[-1500:]).strip()
    return "fail", "; ".join(problems) + "\n" + tail


def lookup(doc: object, dotted: str) -> object:
    """``a.0.b`` in nested dicts and lists; None when absent."""
    for part in dotted.split("."):
        if isinstance(doc, dict):
            doc = doc.get(part)
        elif isinstance(doc, list) and part.isdigit() and int(part) < len(doc):
            doc = doc[int(part)]
        else:
            return None
    return doc


def run_file(path: Path, stage: str | None, keep: bool, slow: bool) -> list[Result]:
    """Run one file's steps, top to bottom, in a scratch copy of its own."""
    if not steps(ROOT / path):
        return []  # nothing to run: no copy
    scratch = Path(tempfile.mkdtemp(prefix="doccheck-"))
    try:
        scratch_copy(scratch)
        runner = FileRun(path, stage, scratch, slow)
        results: list[Result] = []
        try:
            for step in steps(scratch / path):
                step.path = path
                started = time.monotonic()
                result = runner.do(step)
                if result is not None:
                    result.seconds = time.monotonic() - started
                    report(result)
                    results.append(result)
        finally:
            for problem in runner.close():
                print(f"FAIL {path}: {problem}")
                results.append(Result(Step(path, 0, command="(end of file)"), "fail", problem))
        return results
    finally:
        if keep:
            print(f"scratch copy kept: {scratch}")
        else:
            shutil.rmtree(scratch, ignore_errors=True)


def report(r: Result) -> None:
    word = {"pass": "PASS", "fail": "FAIL", "skip": "SKIP"}[r.status]
    shown = r.step.effective
    print(f"{word} {r.step.where} ({r.seconds:.1f} s) {shown}", flush=True)
    if r.status == "skip":
        print(f"     reason: {r.detail}")
    elif r.status == "fail":
        print("     " + r.detail.replace("\n", "\n     "), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="*", type=Path, help="Markdown files (default: all)")
    ap.add_argument("--stage", choices=sorted(STAGES), help="run only this stage's commands")
    ap.add_argument("--list", action="store_true", help="list the steps; run nothing")
    ap.add_argument("--keep", action="store_true", help="keep the scratch copies")
    ap.add_argument("--all", action="store_true", help="run the slow commands too")
    args = ap.parse_args(argv)
    started = time.monotonic()
    files = args.files or default_files()
    stamp = ROOT / ".venv" / ".installed"
    if not stamp.exists() or stamp.stat().st_mtime < (ROOT / "pyproject.toml").stat().st_mtime:
        print("error: .venv is missing or older than pyproject.toml: run `make setup` first")
        return 1
    try:
        planned = {f: steps(ROOT / f) for f in files}
    except DocError as e:
        print(f"error: {e}")
        return 1
    quote_problems = [p for f in files for p in check_quotes(ROOT, f)]
    for p in quote_problems:
        print(f"FAIL {p}")
    if args.list:
        for found in planned.values():
            for s in found:
                what = f"write {s.write}" if s.write else s.effective
                print(f"{s.where}: {what}")
        return 1 if quote_problems else 0
    results = [r for f in files for r in run_file(f, args.stage, args.keep, args.all)]
    return summarize(results, len(quote_problems), time.monotonic() - started)


def summarize(results: list[Result], quote_failures: int, seconds: float) -> int:
    counts = Counter(r.status for r in results)
    ran = counts["pass"] + counts["fail"]
    failed = counts["fail"] + quote_failures
    print(
        f"\ndoccheck: {ran} run, {counts['pass']} passed, {counts['skip']} skipped, "
        f"{failed} failed ({quote_failures} quoted numbers), wall time {seconds:.0f} s"
    )
    reasons = Counter(r.detail for r in results if r.status == "skip")
    for reason, n in reasons.most_common():
        print(f"  skipped {n}: {reason}")
    for r in results:
        if r.status == "fail":
            print(f"  failed: {r.step.where} {r.step.effective}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
