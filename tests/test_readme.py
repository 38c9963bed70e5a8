"""The README is a guide: at most 400 lines, the sections issue 22 names, and links that work.

Reference material and measurement logs live in docs/; this file checks that the README stays
short, that it keeps the sections a newcomer needs (what it is, quick start, using it, reading a
table, plugins, drift checks, where to read more), and that every relative link in the README and
in docs/*.md names a file that exists and, for a Markdown target with an anchor, a heading that
exists there (GitHub's anchor rules, as ``test_repo_hygiene`` reads them).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from test_repo_hygiene import anchors_of

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 400
SECTIONS = ["What it is", "Quick start", "Using it", "Reading a table", "Plugins", "Drift checks", "Where to read more"]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def headings(markdown: str, level: int = 2) -> list[str]:
    """The text of every ATX heading of ``level`` outside fenced code."""
    out, in_code = [], False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and line.startswith("#" * level + " "):
            out.append(line[level + 1:].strip())
    return out


def relative_links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every Markdown link that is not a URL, outside fenced code."""
    out, in_code = [], False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith("```"):
            in_code = not in_code
            continue
        if in_code:
            continue
        for target in LINK.findall(line):
            if not re.match(r"[a-z]+:", target):
                out.append((n, target))
    return out


def broken_links(path: Path) -> list[str]:
    """'file:line: target (why)' for each relative link of ``path`` that leads nowhere."""
    bad = []
    for n, target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path.relative_to(ROOT)}:{n}: {target}"
        if not dest.exists():
            bad.append(f"{where} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors_of(dest.read_text(encoding="utf-8")):
            bad.append(f"{where} (no heading #{anchor} in {dest.name})")
    return bad


def test_readme_is_at_most_400_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_LINES, f"README.md has {n} lines (at most {MAX_LINES}); move reference material to docs/"


def test_readme_has_the_guide_sections_in_order():
    found = headings(README.read_text(encoding="utf-8"))
    positions = []
    for want in SECTIONS:
        hits = [i for i, h in enumerate(found) if h.startswith(want)]
        assert hits, f"README.md lacks a '## {want}' section (has: {found})"
        positions.append(hits[0])
    assert positions == sorted(positions), f"README sections out of order: {found}"


def _section(text: str, title: str) -> str:
    start = text.index("## " + title)
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else len(text)]


def test_quick_start_gives_the_two_commands_and_they_exist():
    """Set up + run the main job on the built-in default data; set up + run the tests."""
    section = _section(README.read_text(encoding="utf-8"), "Quick start")
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    for target in ("demo", "test"):
        assert f"make {target}" in section, f"the quick start does not give `make {target}`"
        assert re.search(rf"^{target}: setup\b", makefile, re.M), f"Makefile target {target} does not depend on setup"
    demo = makefile.split("\ndemo:", 1)[1].split("\n\n", 1)[0]
    assert "snowbench run" in demo, "make demo does not run `snowbench run` (every available filter on the default data)"


def test_reading_a_table_explains_views_markers_and_publishable_numbers():
    section = _section(README.read_text(encoding="utf-8"), "Reading a table")
    for word in ("Per-frame", "Pooled", "†", "‡", "publishable", "n/a", "zero_intensity"):
        assert word in section, f"'Reading a table' does not mention {word!r}"


def test_every_relative_link_in_readme_and_docs_resolves():
    pages = [README, *sorted((ROOT / "docs").glob("*.md"))]
    bad = [b for p in pages for b in broken_links(p)]
    assert not bad, "links to missing files or headings:\n" + "\n".join(bad)


def test_every_docs_page_is_linked_from_the_readme():
    """"Where to read more" reaches every page, so nothing moved out of the README is lost."""
    linked = {(README.parent / t.partition("#")[0]).resolve() for _, t in relative_links(README)}
    missing = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link (add a row to 'Where to read more'): {missing}"


def test_the_link_check_can_fail(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A\n\n## Some heading\n")
    page = tmp_path / "README.md"
    page.write_text("[ok](docs/a.md) [ok](docs/a.md#some-heading) [url](https://x.org/y)\n"
                    "[gone](docs/b.md) [bad anchor](docs/a.md#nope)\n```\n[in code](nowhere.md)\n```\n")
    assert broken_links(page) == ["README.md:2: docs/b.md (no such file)",
                                  "README.md:2: docs/a.md#nope (no heading #nope in a.md)"]
