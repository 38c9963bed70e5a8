"""tools/regen_docs.py: the docs' stored-run tables are what `snowbench show` prints for those runs.

The check of the repository itself is the guard: a table typed by hand, or left behind by a
change of a stored run or of the table code, fails it. The other tests plant stale, unknown and
unclosed blocks and compare the regenerated text with the output of a separate `snowbench show`
process.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "regen_docs.py"
BASELINE = ROOT / "results" / "baselines" / "wads-mini"


def _load():
    spec = importlib.util.spec_from_file_location("regen_docs", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


regen = _load()


def _show_md(run: Path) -> str:
    """`snowbench show RUN --format md` in its own process (the console script beside this Python)."""
    exe = Path(sys.executable).with_name("snowbench")
    cmd = [str(exe)] if exe.exists() else [shutil.which("snowbench") or "snowbench"]
    out = subprocess.run([*cmd, "show", str(run), "--format", "md"], capture_output=True, text=True, check=True)
    return out.stdout


@pytest.mark.slow
def test_the_docs_are_up_to_date():
    out = subprocess.run([sys.executable, str(SCRIPT), "--check"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, f"stale docs (run `.venv/bin/python tools/regen_docs.py`):\n{out.stdout}{out.stderr}"


def test_every_block_is_used_and_every_run_exists():
    text = "\n".join(p.read_text(encoding="utf-8") for p in regen.default_docs())
    for name, block in regen.BLOCKS.items():
        assert f"<!-- regen:{name} -->" in text, f"block {name} is quoted by no doc"
        assert (ROOT / block.run / "records.csv").is_file(), f"block {name}: {block.run} is not a stored run"


@pytest.mark.slow
def test_a_stale_block_is_found_then_rewritten_to_what_show_prints(tmp_path):
    doc = tmp_path / "page.md"
    doc.write_text("# Page\n\nbefore\n<!-- regen:wads-mini-baseline -->\n| old | table |\n"
                   "<!-- /regen:wads-mini-baseline -->\nafter\n", encoding="utf-8")
    report = tmp_path / "out.txt"
    with report.open("w") as fh:
        assert regen.run([doc], check=True, out=fh) == 1
    assert "regen:wads-mini-baseline is stale" in report.read_text()
    assert "| old | table |" in doc.read_text()          # --check writes nothing

    assert regen.run([doc], check=False, out=open(tmp_path / "log.txt", "w")) == 0
    text = doc.read_text(encoding="utf-8")
    body = text.split("<!-- regen:wads-mini-baseline -->\n", 1)[1].split("<!-- /regen:wads-mini-baseline -->", 1)[0]
    assert body.strip() == _show_md(BASELINE).strip()
    assert text.startswith("# Page\n\nbefore\n") and text.endswith("<!-- /regen:wads-mini-baseline -->\nafter\n")
    assert regen.run([doc], check=True, out=open(tmp_path / "log2.txt", "w")) == 0


def test_unknown_and_unclosed_blocks_are_errors(tmp_path, capsys):
    unknown = tmp_path / "u.md"
    unknown.write_text("<!-- regen:no-such-table -->\nx\n<!-- /regen:no-such-table -->\n")
    with pytest.raises(regen.RegenError, match="unknown block regen:no-such-table"):
        regen.run([unknown], check=True)
    unclosed = tmp_path / "c.md"
    unclosed.write_text("<!-- regen:wads-mini-baseline -->\n| a |\n")
    assert regen.main([str(unclosed), "--check"]) == 2
    assert "never closed" in capsys.readouterr().err


def test_a_missing_run_directory_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setitem(regen.BLOCKS, "gone", regen.Block("results/baselines/no-such-run"))
    doc = tmp_path / "g.md"
    doc.write_text("<!-- regen:gone -->\n<!-- /regen:gone -->\n")
    with pytest.raises(regen.RegenError, match="no-such-run not found"):
        regen.run([doc], check=True)
