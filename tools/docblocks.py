"""The executable parts of the project's Markdown: shell commands, files to write, quotes.

`tools/doccheck.py` runs what this module finds. In a Markdown file:

- a **command block** is a fenced block tagged ``sh``, ``bash``, ``shell``, ``console`` or
  untagged, or a 4-space indented block whose first line starts with a command word
  (``damn``, ``make``, ``python``, ``.venv/bin/``...). Each line is one command (``$ ``
  prompts dropped, ``\\`` continuations joined; a trailing ``# ...`` is a shell comment).
- its **expectation** is the HTML comment right after it (blank lines between are fine),
  invisible when rendered::

      <!-- doccheck: exit=0 contains="MISSION COMPLETE" json.goal_reached=true -->

  One comment covers every command of the block; in a block of several commands a line
  ``N: ...`` of the comment (N from 1; or ``N-M: ...``, commands N to M) adds to, or
  overrides, it for the N-th command::

      <!-- doccheck: timeout=60
        1: run="damn demo --speedup 10 --json" json.goal_reached=true
        2: skip reason="needs a pan-tilt head on /dev/ttyUSB0"
      -->

  A command without an expectation is an error ("no expectation").
- a **file block** is any fenced block (``python``, ``toml``...) with the comment
  ``<!-- doccheck: write=PATH -->`` right *before* it: its text is written to PATH (in the
  scratch copy) when the runner reaches it.
- a **quote** is a number followed by ``<!-- from docs/X.md#NAME -->``; the number must
  equal the one docs/X.md marks ``NUMBER<!-- quote NAME -->`` (and its unit, when the mark
  has one: a table cell's often has none).

Expectation keys (values quoted with "..." when they hold spaces):
``exit=N`` (default 0), ``contains=TEXT`` (repeatable; stdout or stderr), ``absent=TEXT``
(repeatable: in neither), ``json.A.B=V``
(stdout's JSON; V a JSON literal, else a string; ``A.0`` indexes a list), ``writes=PATH``
(repeatable: a non-empty file afterwards), ``timeout=S`` (default 60), ``run=CMD`` (run
this shorter variant instead, said in the annotation so a reader sees it), ``skip
reason=TEXT``, ``stage=netns|peers`` (runs only in that CI stage, else skipped with its
reason), ``session=NAME`` (runs inside the deployment session NAME), ``up`` (this command
is NAME's ``damn up``: started in the background, the next commands wait for it; or
``up="damn up FILE"``: that, started before this command),
``end`` (after this command the runner ends the session: ``damn down``, and waits for its
``damn up`` to exit), ``background`` (started, not waited for; ended with the file), ``retry=S`` (re-run it
until it passes, for up to S seconds: it waits on a state, e.g. a swap done), ``slow`` (a
full mission of its own: run only with ``--all``, else skipped, saying so).
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

COMMAND_WORDS = ("damn", "make", "python", "python3", ".venv/bin/", "head", "cd", "cp", "mkdir")
SHELL_TAGS = ("sh", "bash", "shell", "console", "")
FLAGS = ("skip", "up", "end", "background", "slow")
KEYS = (
    "exit",
    "contains",
    "absent",
    "writes",
    "timeout",
    "retry",
    "run",
    "reason",
    "stage",
    "session",
    "write",
    "up",
)
REPEATED = ("contains", "absent", "writes")

_FENCE = re.compile(r"^(```+|~~~+)\s*([\w+-]*)")
_COMMENT = re.compile(r"<!--\s*doccheck:(.*?)-->", re.S)
_LINE_PREFIX = re.compile(r"^\s*(\d+)(?:-(\d+))?:\s*(.*)$")
_QUOTE_FROM = re.compile(r"(-?\d+(?:\.\d+)?)\s*(%|[A-Za-z²]+)?\s*<!--\s*from\s+(\S+?)#(\S+)\s*-->")
_QUOTE_MARK = re.compile(r"(-?\d+(?:\.\d+)?)\s*(%|[A-Za-z²]+)?\s*<!--\s*quote\s+(\S+)\s*-->")


class DocError(ValueError):
    """A malformed annotation, or a command without one: names the file and line."""


@dataclass
class Expect:
    """What one command must do (parsed from its annotation)."""

    exit: int = 0
    contains: list[str] = field(default_factory=list)
    absent: list[str] = field(default_factory=list)
    json: dict[str, object] = field(default_factory=dict)
    writes: list[str] = field(default_factory=list)
    timeout: float = 60.0
    retry: float = 0.0  # seconds to keep re-running it until it passes (waits on a state)
    run: str | None = None
    skip: bool = False
    reason: str = ""
    stage: str | None = None
    session: str | None = None
    up: bool = False
    up_with: str | None = None  # the session's `damn up`, started before this command
    end: bool = False
    background: bool = False
    slow: bool = False


@dataclass
class Step:
    """One thing the runner does, in document order: run a command or write a file."""

    path: Path
    line: int  # 1-based line of the command (or of the file block's fence)
    command: str = ""
    expect: Expect = field(default_factory=Expect)
    write: str | None = None  # a file block: the path it is written to
    text: str = ""  # a file block's contents

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"

    @property
    def effective(self) -> str:
        """The command the runner runs: the annotation's shorter variant, if any."""
        return self.expect.run or self.command


def parse_fields(text: str, where: str) -> dict[str, list[str]]:
    """``a=1 b="x y" flag`` -> {"a": ["1"], "b": ["x y"], "flag": [""]}."""
    try:
        tokens = shlex.split(text, posix=True)
    except ValueError as e:
        raise DocError(f"{where}: doccheck annotation: {e}") from None
    out: dict[str, list[str]] = {}
    for tok in tokens:
        key, sep, value = tok.partition("=")
        if not sep and key not in FLAGS:
            raise DocError(f"{where}: doccheck annotation: unknown flag {key!r}")
        if sep and key not in KEYS and not key.startswith("json."):
            raise DocError(f"{where}: doccheck annotation: unknown key {key!r}")
        out.setdefault(key, []).append(value)
    return out


def apply_fields(expect: Expect, fields: dict[str, list[str]], where: str) -> None:
    """Set ``expect``'s attributes from parsed annotation fields (later fields win)."""
    import json

    for key, values in fields.items():
        if key.startswith("json."):
            raw = values[-1]
            try:
                expect.json[key[5:]] = json.loads(raw)
            except json.JSONDecodeError:
                expect.json[key[5:]] = raw
        elif key in REPEATED:
            getattr(expect, key).extend(values)
        elif key == "up" and values[-1]:
            expect.up_with = values[-1]
        elif key in FLAGS:
            setattr(expect, key, True)
        elif key in ("exit", "timeout", "retry"):
            try:
                setattr(expect, key, int(values[-1]) if key == "exit" else float(values[-1]))
            except ValueError:
                raise DocError(f"{where}: doccheck: {key}={values[-1]!r} is no number") from None
        elif key == "stage" and values[-1] not in ("netns", "peers"):
            raise DocError(f"{where}: doccheck: stage must be netns or peers")
        elif key != "write":
            setattr(expect, key, values[-1])


def split_commands(lines: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """The commands of a block's lines: prompts dropped, continuations joined, blanks and
    comment-only lines skipped."""
    out: list[tuple[int, str]] = []
    pending: tuple[int, str] | None = None
    for n, raw in lines:
        text = raw.strip()
        if text.startswith("$ "):
            text = text[2:]
        if pending is not None:
            n, text = pending[0], pending[1] + " " + text
            pending = None
        if not text or text.startswith("#"):
            continue
        if text.endswith("\\"):
            pending = (n, text[:-1].rstrip())
            continue
        out.append((n, text))
    return out


def _is_command_line(text: str) -> bool:
    return text.lstrip().startswith(COMMAND_WORDS)


@dataclass
class _Block:
    start: int  # line of the fence or of the indented block's first line (1-based)
    end: int  # line after the block (0-based index of the next line)
    tag: str | None  # fence tag, or None for an indented block
    lines: list[tuple[int, str]]


def _blocks(lines: list[str]) -> list[_Block]:
    blocks: list[_Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if m:
            fence, body = m.group(1), []
            j = i + 1
            while j < len(lines) and not lines[j].startswith(fence):
                body.append((j + 1, lines[j]))
                j += 1
            blocks.append(_Block(i + 1, j + 1, m.group(2).lower(), body))
            i = j + 1
            continue
        prev_blank = i == 0 or not lines[i - 1].strip()
        if prev_blank and lines[i].startswith("    ") and lines[i].strip():
            body = []
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                body.append((j + 1, lines[j][4:]))
                j += 1
            while body and not body[-1][1].strip():
                body.pop()
            blocks.append(_Block(i + 1, i + len(body), None, body))
            i = j
            continue
        i += 1
    return blocks


def _comment_at(lines: list[str], index: int, step: int) -> tuple[str, int] | None:
    """The doccheck comment starting at ``index`` (skipping blank lines in direction
    ``step``): its body and its first line (1-based)."""
    while 0 <= index < len(lines) and not lines[index].strip():
        index += step
    if not 0 <= index < len(lines):
        return None
    if step < 0:  # from the comment's last line up to its first
        if not lines[index].rstrip().endswith("-->"):
            return None
        while index > 0 and "<!--" not in lines[index]:
            index -= 1
    if not lines[index].lstrip().startswith("<!-- doccheck:"):
        return None
    text = "\n".join(lines[index:])
    m = _COMMENT.match(text.lstrip())
    if m is None:
        raise DocError(f"line {index + 1}: unclosed doccheck comment")
    return m.group(1), index + 1


def steps(path: Path, text: str | None = None) -> list[Step]:
    """Every command and file block of one Markdown file, in order, with expectations."""
    source = path.read_text() if text is None else text
    lines = source.splitlines()
    out: list[Step] = []
    for block in _blocks(lines):
        before = _comment_at(lines, block.start - 2, -1)
        if before is not None and "write=" in before[0]:
            target = parse_fields(before[0], f"{path}:{before[1]}").get("write", [""])[-1]
            body = "".join(t + "\n" for _, t in block.lines)
            out.append(Step(path, block.start, write=target, text=body))
            continue
        if block.tag is None:
            first = next((t for _, t in block.lines if t.strip()), "")
            if not _is_command_line(first):
                continue
        elif block.tag not in SHELL_TAGS:
            continue
        commands = split_commands(block.lines)
        if not commands:
            continue
        after = _comment_at(lines, block.end, +1)
        out.extend(_with_expectations(path, commands, after))
    return out


def _with_expectations(
    path: Path, commands: list[tuple[int, str]], comment: tuple[str, int] | None
) -> list[Step]:
    if comment is None:
        raise DocError(f"{path}:{commands[0][0]}: no expectation for {commands[0][1]!r}")
    body, at = comment
    common: list[str] = []
    per: dict[int, list[str]] = {}
    for raw in body.splitlines():
        m = _LINE_PREFIX.match(raw)
        if m:
            first = int(m.group(1))
            for k in range(first, int(m.group(2) or first) + 1):
                per.setdefault(k, []).append(m.group(3))
        elif raw.strip():
            common.append(raw.strip())
    if any(k < 1 or k > len(commands) for k in per):
        raise DocError(f"{path}:{at}: doccheck names a command past the block's {len(commands)}")
    out = []
    for k, (n, command) in enumerate(commands, start=1):
        where = f"{path}:{n}"
        expect = Expect()
        apply_fields(expect, parse_fields(" ".join(common), where), where)
        apply_fields(expect, parse_fields(" ".join(per.get(k, [])), where), where)
        if expect.skip and not expect.reason:
            raise DocError(f"{where}: doccheck skip needs reason=...")
        out.append(Step(path, n, command=command, expect=expect))
    return out


@dataclass(frozen=True)
class Quote:
    """A number a Markdown file quotes from another, or one a file marks as quotable."""

    path: Path
    line: int
    value: float
    unit: str
    target: str  # "docs/X.md#NAME" for a quote; "NAME" for a mark


def _numbers(path: Path, pattern: re.Pattern[str], text: str) -> list[Quote]:
    out = []
    for m in pattern.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        target = "#".join(g for g in m.groups()[2:] if g)
        out.append(Quote(path, line, float(m.group(1)), m.group(2) or "", target))
    return out


def check_quotes(root: Path, path: Path) -> list[str]:
    """Every ``N<!-- from F#NAME -->`` in ``path`` against ``F``'s ``N<!-- quote NAME -->``:
    the disagreements (and dangling references), one line each."""
    problems = []
    marks: dict[str, dict[str, Quote]] = {}
    for q in _numbers(path, _QUOTE_FROM, (root / path).read_text()):
        doc, name = q.target.split("#", 1)
        if doc not in marks:
            source = root / doc
            if not source.exists():
                problems.append(f"{path}:{q.line}: quotes {doc}, which does not exist")
                continue
            marks[doc] = {m.target: m for m in _numbers(Path(doc), _QUOTE_MARK, source.read_text())}
        mark = marks[doc].get(name)
        if mark is None:
            problems.append(f"{path}:{q.line}: {doc} marks no number '{name}'")
        elif mark.value != q.value or mark.unit not in ("", q.unit):
            problems.append(
                f"{path}:{q.line}: quotes {q.value:g}{q.unit} as {doc}#{name}, "
                f"which says {mark.value:g}{mark.unit} ({doc}:{mark.line})"
            )
    return problems
