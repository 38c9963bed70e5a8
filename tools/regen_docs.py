#!/usr/bin/env python3
"""Regenerate the result tables quoted in README.md and docs/*.md from stored runs.

A table that comes from a stored run directory sits in a Markdown file between two marker
comments::

    <!-- regen:NAME -->
    ...generated text, rewritten by this script...
    <!-- /regen:NAME -->

``NAME`` is a key of :data:`BLOCKS`, which says which run directory and which
``snowbench show`` options produce the text. The text is exactly what ``snowbench show``
prints, so a table in the docs is the stored run's table, never a copy typed by hand.

Usage (from the repository root, in the project's venv)::

    .venv/bin/python tools/regen_docs.py            # rewrite every stale block in place
    .venv/bin/python tools/regen_docs.py --check    # exit 1 and name each stale block; write nothing
    .venv/bin/python tools/regen_docs.py --list     # the block names and the command behind each

Exit status: 0 when every block is (or now is) up to date, 1 with ``--check`` when a block is
stale, 2 for a marker this script does not know, an unclosed marker or a run directory that is
missing or cannot be shown.

What it does not regenerate: timings and other measurement logs (docs/performance.md lists
them), because they come from benchmark scripts run at a stated time under a stated load, not
from stored runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Block:
    """One generated table: ``snowbench show RUN ARGS...`` with RUN relative to the repository root."""

    run: str
    args: tuple[str, ...] = ("--format", "md")
    about: str = ""

    def argv(self, root: Path) -> list[str]:
        return ["show", str(root / self.run), *self.args]

    def command(self) -> str:
        return " ".join(["snowbench show", self.run, *self.args])


#: accuracy columns only: the latencies of these runs were taken on a loaded machine (see each COMMAND.md)
ACCURACY = ("--format", "md", "--metrics", "p,r,f1,f3,f5,iou,mean_f1")

BLOCKS: dict[str, Block] = {
    "wads-mini-baseline": Block("results/baselines/wads-mini",
                                about="every built-in filter, first 3 wads-mini frames (benchmarks/make_baselines.sh)"),
    "wads-mini-all-filters": Block("results/examples/wads-mini-all-filters",
                                   about="every built-in filter on all 12 wads-mini frames (its COMMAND.md)"),
    "synthetic-default-baseline": Block("results/baselines/synthetic-default",
                                        about="every built-in filter, first 4 synthetic-default scans (benchmarks/make_baselines.sh)"),
    "accuracy-classical-wads-mini": Block("results/examples/accuracy-classical-wads-mini", ACCURACY,
                                          about="benchmarks/accuracy_classical.py: classical filters, DROR variants, 12 wads-mini frames"),
    "accuracy-classical-lior": Block("results/examples/accuracy-classical-wads-mini", (*ACCURACY, "--filters", "lior,dlior,ddior"),
                                     about="the LIOR, D-LIOR and DDIOR rows of accuracy-classical-wads-mini"),
    "lisnownet-wads-validation": Block("results/examples/lisnownet-wads-shipped/validation", ACCURACY,
                                       about="benchmarks/lisnownet_wads.py --checkpoint (shipped weights), frames 042231-042234, "
                                             "three labelings"),
    "lisnownet-wads-tau": Block("results/examples/lisnownet-wads-shipped/tau-sensitivity", ACCURACY,
                                about="benchmarks/lisnownet_wads.py --checkpoint (shipped weights): its tau sweep"),
    "lisnownet-wads-30-epochs-validation": Block("results/examples/lisnownet-wads-30-epochs/validation", ACCURACY,
                                                 about="benchmarks/lisnownet_wads.py --epochs 30: trained model, shipped "
                                                       "weights, classical filters, three labelings"),
    "lisnownet-wads-30-epochs-tau": Block("results/examples/lisnownet-wads-30-epochs/tau-sensitivity", ACCURACY,
                                          about="benchmarks/lisnownet_wads.py --epochs 30: the trained model's tau sweep"),
    "liornet-wads-synthetic-weights": Block("results/examples/liornet-wads-synthetic-weights", ACCURACY,
                                            about="benchmarks/liornet_wads.py --checkpoint (shipped synthetic weights), "
                                                  "frames 042231-042234"),
}

OPEN = re.compile(r"^<!-- regen:([A-Za-z0-9_.-]+) -->[ \t]*$", re.M)


class RegenError(Exception):
    """A doc or a block that cannot be regenerated (exit 2)."""


def default_docs(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def render(block: Block, root: Path = ROOT) -> str:
    """What ``snowbench show`` prints for the block's run, as the text between the markers."""
    if not (root / block.run).is_dir():
        raise RegenError(f"run directory {block.run} not found (needed by `{block.command()}`)")
    from snowbench.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(block.argv(root))
        except SystemExit as exc:  # argparse and the CLI's own exits
            rc = exc.code if isinstance(exc.code, int) else 1
    if rc != 0:
        detail = err.getvalue().strip().splitlines()
        raise RegenError(f"`{block.command()}` exited {rc}: {detail[-1] if detail else 'no message'}")
    return "\n" + out.getvalue().strip("\n") + "\n\n"


def regenerate(text: str, where: str, cache: dict[str, str], root: Path = ROOT) -> tuple[str, list[str]]:
    """``text`` with every block rewritten, and the names of the blocks that changed."""
    pieces, changed, pos = [], [], 0
    for m in OPEN.finditer(text):
        if m.start() < pos:
            continue
        name = m.group(1)
        close = f"<!-- /regen:{name} -->"
        end = text.find(close, m.end())
        if end < 0:
            raise RegenError(f"{where}: marker regen:{name} is never closed (expected a line {close})")
        if name not in BLOCKS:
            raise RegenError(f"{where}: unknown block regen:{name}; known: {', '.join(sorted(BLOCKS))}")
        if name not in cache:
            cache[name] = render(BLOCKS[name], root)
        body_start = m.end()
        old = text[body_start:end]
        new = cache[name]
        if old != new:
            changed.append(name)
        pieces += [text[pos:body_start], new]
        pos = end
    pieces.append(text[pos:])
    return "".join(pieces), changed


def run(paths: list[Path], check: bool, root: Path = ROOT, out=sys.stdout) -> int:
    cache: dict[str, str] = {}
    stale = []
    for path in paths:
        text = path.read_text(encoding="utf-8")
        try:
            rel = path.relative_to(root)
        except ValueError:
            rel = path
        new, changed = regenerate(text, str(rel), cache, root)
        for name in changed:
            stale.append(f"{rel}: regen:{name} is stale (`{BLOCKS[name].command()}`)")
        if changed and not check:
            path.write_text(new, encoding="utf-8")
    for line in stale:
        print(("stale: " if check else "rewrote: ") + line, file=out)
    if check and stale:
        print("run `.venv/bin/python tools/regen_docs.py` and commit the result", file=out)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="*", type=Path, help="Markdown files (default: README.md and docs/*.md)")
    ap.add_argument("--check", action="store_true", help="exit 1 if a block is stale; write nothing")
    ap.add_argument("--list", action="store_true", help="print each block's name and command")
    args = ap.parse_args(argv)
    if args.list:
        for name, block in BLOCKS.items():
            print(f"{name}: {block.command()}  ({block.about})")
        return 0
    paths = args.paths or default_docs()
    try:
        return run(paths, args.check)
    except (RegenError, OSError) as exc:
        print(f"regen_docs: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
