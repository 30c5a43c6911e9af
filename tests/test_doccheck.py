"""The doc runner's parts that run no command: finding commands and their annotations
(tools/docblocks.py), judging an output (tools/doccheck.verdict), quoted numbers, and the
shipped docs themselves (every command annotated, every quoted number equal to its doc's)."""

from __future__ import annotations

from pathlib import Path

import pytest
from tools.docblocks import DocError, check_quotes, steps
from tools.doccheck import default_files, verdict

ROOT = Path(__file__).resolve().parent.parent
MD = Path("x.md")


def parse(text: str) -> list:
    return steps(MD, text)


def test_fenced_and_indented_commands_take_the_comment_after_them() -> None:
    found = parse(
        "Intro\n\n```sh\ndamn demo --json\n```\n\n"
        '<!-- doccheck: json.reached_goal=true contains="a b" timeout=5 -->\n\n'
        "Then:\n\n    damn figure3 --out f.png   # a comment\n    damn ps\n\n"
        '<!-- doccheck:\n  1: writes=f.png\n  2: skip reason="no deployment"\n-->\n'
    )
    assert [s.command for s in found] == [
        "damn demo --json",
        "damn figure3 --out f.png   # a comment",
        "damn ps",
    ]
    assert found[0].expect.json == {"reached_goal": True}
    assert found[0].expect.contains == ["a b"]
    assert found[0].expect.timeout == 5
    assert found[1].expect.writes == ["f.png"]
    assert not found[1].expect.skip
    assert found[2].expect.skip
    assert found[2].expect.reason == "no deployment"
    assert found[1].line == 11


def test_a_command_without_an_expectation_is_an_error() -> None:
    with pytest.raises(DocError, match=r"x.md:3: no expectation for 'make demo'"):
        parse("Try:\n\n    make demo\n\nThe end.\n")
    with pytest.raises(DocError, match="no expectation"):
        parse("```bash\ndamn ps\n```\n")


def test_output_and_prose_blocks_are_not_commands() -> None:
    text = "Out:\n\n    MISSION COMPLETE\n\n```python\nprint(1)\n```\n\n```text\nx\n```\n"
    assert parse(text) == []


def test_a_file_block_is_written_where_its_comment_says() -> None:
    (step,) = parse("<!-- doccheck: write=pkg/m.py -->\n```python\nX = 1\n```\n")
    assert step.write == "pkg/m.py"
    assert step.text == "X = 1\n"


def test_ranges_variants_sessions_and_bad_annotations() -> None:
    found = parse(
        "```sh\ndamn up d.toml\ndamn ps\ndamn down\n```\n"
        '<!-- doccheck: timeout=9\n  1-3: session=s\n  1: up\n  2: run="damn ps --json" retry=5\n-->\n'
    )
    assert [s.expect.session for s in found] == ["s", "s", "s"]
    assert [s.expect.up for s in found] == [True, False, False]
    assert found[1].effective == "damn ps --json"
    assert found[1].expect.retry == 5
    with pytest.raises(DocError, match="unknown key 'exits'"):
        parse("```sh\ndamn ps\n```\n<!-- doccheck: exits=0 -->\n")
    with pytest.raises(DocError, match="skip needs reason"):
        parse("```sh\ndamn ps\n```\n<!-- doccheck: skip -->\n")
    with pytest.raises(DocError, match="past the block's 1"):
        parse("```sh\ndamn ps\n```\n<!-- doccheck:\n 2: exit=1\n-->\n")


def test_verdict_names_every_difference(tmp_path: Path) -> None:
    (step,) = parse(
        "```sh\ndamn demo\n```\n"
        "<!-- doccheck: exit=0 contains=done absent=oops json.a.0.b=2 writes=f.png -->\n"
    )
    (tmp_path / "f.png").write_bytes(b"x")
    assert verdict(step, 0, '{"a": [{"b": 2}]}', "done", tmp_path) == ("pass", "")
    status, detail = verdict(step, 1, '{"a": [{"b": 3}]}', "oops", tmp_path / "none")
    assert status == "fail"
    for part in ("exit 1, expected 0", "lacks 'done'", "has 'oops'", "json.a.0.b is 3", "f.png"):
        assert part in detail


def test_a_quoted_number_must_equal_its_docs(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "nav.md").write_text(
        "fusion 100%<!-- quote fusion --> and **231<!-- quote rss -->**\n"
    )
    (tmp_path / "R.md").write_text(
        "fusion 100 %<!-- from docs/nav.md#fusion -->, 231 MB<!-- from docs/nav.md#rss -->\n"
    )
    assert check_quotes(tmp_path, Path("R.md")) == []
    (tmp_path / "R.md").write_text(
        "fusion 91 %<!-- from docs/nav.md#fusion -->\nx 3<!-- from docs/nav.md#gone -->\n"
        "y 1<!-- from docs/none.md#a -->\n"
    )
    problems = check_quotes(tmp_path, Path("R.md"))
    assert problems == [
        "R.md:1: quotes 91% as docs/nav.md#fusion, which says 100% (docs/nav.md:1)",
        "R.md:2: docs/nav.md marks no number 'gone'",
        "R.md:3: quotes docs/none.md, which does not exist",
    ]


def test_the_shipped_docs_annotate_every_command_and_quote_their_docs() -> None:
    files = default_files(ROOT)
    assert Path("README.md") in files
    assert Path("docs/tutorial.md") in files
    found = {f: steps(ROOT / f) for f in files}  # raises DocError on a bare command
    assert sum(1 for s in found[Path("docs/tutorial.md")] if s.write) >= 3
    assert [p for f in files for p in check_quotes(ROOT, f)] == []
    readme = (ROOT / "README.md").read_text()
    assert readme.count("<!-- from docs/navigation.md#") >= 4
