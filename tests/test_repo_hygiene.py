"""The repository cites only what a user of it can read.

1. No tracked file outside ``results/`` (stored run records) points at developer notes that live
   outside the repository: the notes file of the project's developers, its ``shared`` docs
   folder, the design-notes file, the LIORNet paper's TeX source or a notes folder.
2. Every link to a section of ``docs/sources.md`` (``docs/sources.md#<anchor>``, relative
   ``sources.md#<anchor>`` links in docs/, and ``(#<anchor>)`` links inside sources.md) names a
   heading that exists there, with GitHub's anchor rules.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ROOT / "docs" / "sources.md"

# Built from pieces so that this file does not match itself.
FORBIDDEN = {
    "developer notes file": re.compile(re.escape("REFERENCE" + ".md")),
    "shared docs folder": re.compile(re.escape("shared" + "/docs")),
    "design-notes file": re.compile(re.escape("DESIGN" + "-NOTES")),
    "LIORNet paper source": re.compile(re.escape("liornet-paper" + ".tex")),
    "notes folder": re.compile(r"(?<![\w.])\." + "notes" + r"/"),
}
SKIP_DIRS = {".git", ".venv", "results", "__pycache__", "build", "dist", ".ruff_cache",
             ".pytest_cache", ".benchmarks", "node_modules"}
LINK = re.compile(r"sources\.md#([A-Za-z0-9_-]+)")
LOCAL_LINK = re.compile(r"\]\(#([A-Za-z0-9_-]+)\)")


def tracked_files(root: Path = ROOT) -> list[Path]:
    """Tracked and new non-ignored files (``git ls-files``), else every file under ``root`` outside SKIP_DIRS."""
    if shutil.which("git") and (root / ".git").exists():
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                             capture_output=True, check=False)
        if out.returncode == 0:
            return [root / p for p in out.stdout.decode().split("\0") if p]
    if not os.access(root, os.R_OK):
        pytest.skip(f"neither git nor a readable tree at {root}: cannot list the repository's files")
    files = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        files += [Path(dirpath) / f for f in filenames]
    return files


def read_text(path: Path) -> str | None:
    """The file's text, or None for binary files (weights, images) and unreadable ones."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if b"\0" in data[:8192]:
        return None
    return data.decode("utf-8", errors="replace")


def text_lines(files: list[Path], root: Path = ROOT):
    """(path, path relative to root, line number, line) of every text file outside results/
    (stored runs record what the code said when they were made)."""
    for path in files:
        rel = path.relative_to(root)
        if rel.parts and rel.parts[0] == "results":
            continue
        text = read_text(path)
        if text is None:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            yield path, rel, lineno, line


def forbidden_mentions(files: list[Path], root: Path = ROOT) -> list[str]:
    """'path:line: what' for every mention of a document outside the repository."""
    hits = []
    for _, rel, lineno, line in text_lines(files, root):
        for what, pattern in FORBIDDEN.items():
            if pattern.search(line):
                hits.append(f"{rel}:{lineno}: {what}: {line.strip()[:120]}")
    return hits


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to '-'."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors_of(markdown: str) -> set[str]:
    """Anchors of every ATX heading, with GitHub's -1, -2 suffixes for repeats."""
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            a = github_anchor(m.group(1))
            n = seen.get(a, 0)
            out.add(a if n == 0 else f"{a}-{n}")
            seen[a] = n + 1
    return out


def broken_links(files: list[Path], anchors: set[str], sources: Path = SOURCES,
                 root: Path = ROOT) -> tuple[list[str], int]:
    """('path:line: #anchor' for links to a missing section, number of links checked)."""
    broken, n = [], 0
    for path, rel, lineno, line in text_lines(files, root):
        found = LINK.findall(line)
        if path == sources:
            found += LOCAL_LINK.findall(line)
        for a in found:
            n += 1
            if a not in anchors:
                broken.append(f"{rel}:{lineno}: #{a}")
    return broken, n


def test_no_mention_of_documents_outside_the_repository():
    hits = forbidden_mentions(tracked_files())
    assert not hits, "cite the primary source (see docs/sources.md) instead of:\n" + "\n".join(hits)


def test_every_sources_link_points_to_an_existing_section():
    assert SOURCES.is_file(), "docs/sources.md is missing"
    anchors = anchors_of(SOURCES.read_text(encoding="utf-8"))
    assert {"dror", "dsor", "lior", "lisnownet", "liornet", "wads", "measured"} <= anchors
    broken, n = broken_links(tracked_files(), anchors)
    assert n >= 20, f"only {n} links to docs/sources.md found: is the link pattern still right?"
    assert not broken, "links to sections that docs/sources.md does not have:\n" + "\n".join(broken)


def test_the_checks_can_fail(tmp_path):
    """Each check flags a planted mistake (and passes on the clean version of the file)."""
    (tmp_path / "results").mkdir()
    bad = tmp_path / "mod.py"
    bad.write_text('"""See ' + "REFERENCE" + '.md §3 and the ' + "." + 'notes/ folder."""\n'
                   "t.notes.append('x')  # an attribute, not a folder\n")
    stored = tmp_path / "results" / "manifest.json"
    stored.write_text('{"citation": "' + "liornet-paper" + '.tex"}')
    hits = forbidden_mentions([bad, stored], root=tmp_path)
    assert [h.split(": ")[1] for h in hits] == ["developer notes file", "notes folder"]
    assert all(h.startswith("mod.py:1:") for h in hits)
    clean = tmp_path / "clean.py"
    clean.write_text('"""See Charron et al. 2018 (docs/sources.md#dror)."""\n')
    assert forbidden_mentions([clean], root=tmp_path) == []

    src = tmp_path / "sources.md"
    src.write_text("# Sources\n\n## DROR\n\n## 3D-OutDet\n\n## D-LIOR\n\n## Measured\n\nsee [m](#measured)"
                   " and [x](#nowhere)\n```\n## not a heading\n```\n")
    anchors = anchors_of(src.read_text())
    assert anchors == {"sources", "dror", "3d-outdet", "d-lior", "measured"}
    doc = tmp_path / "doc.md"
    doc.write_text("(docs/sources.md#dror) [a](sources.md#3d-outdet) docs/sources.md#dsor\n")
    broken, n = broken_links([doc, src], anchors, sources=src, root=tmp_path)
    assert n == 5
    assert broken == ["doc.md:1: #dsor", "sources.md:11: #nowhere"]
