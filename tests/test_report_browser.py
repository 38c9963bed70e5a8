"""The HTML report in a real browser: headless Chromium loads it, every image decodes, no
console errors or uncaught exceptions, the tables are there.

Chromium comes from the system's packages (Debian: ``chromium``). When it is missing the test
installs it where that is allowed: as root with apt-get and ``SNOWBENCH_NO_BROWSER_INSTALL``
unset (measured: 28 s from the Debian 12 mirror on the 2-core VM, so CI may do it too);
otherwise it skips with the exact command.

How the page is checked: a copy of report.html gets a small script at the start of <head> that
records ``console.error``/``console.warn`` calls and uncaught errors, then after ``load`` writes
a JSON verdict (images, decoded sizes, tables) into the DOM; ``chromium --headless
--dump-dom`` prints that DOM. Chromium's own console log (``--enable-logging=stderr``) is
checked as well, for messages the page script cannot see (e.g. blocked resources).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import reportkit

from snowbench.report.build import build_report

INSTALL_CMD = "apt-get install -y chromium"  # as root; else: sudo apt-get install -y chromium
_BINARIES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

_PROBE = """<script>
(function () {
  var log = window.__snowbench = {console: [], errors: []};
  ["error", "warn"].forEach(function (k) {
    var orig = console[k];
    console[k] = function () { log.console.push(k + ": " + Array.prototype.join.call(arguments, " ")); orig.apply(console, arguments); };
  });
  window.addEventListener("error", function (e) {
    log.errors.push((e.target && e.target.tagName ? e.target.tagName + " failed: " + (e.target.src || "") : String(e.message)));
  }, true);
  window.addEventListener("load", function () {
    var imgs = Array.prototype.map.call(document.images, function (im) {
      return {src: im.src.slice(0, 60), complete: im.complete, w: im.naturalWidth, h: im.naturalHeight};
    });
    var cells = Array.prototype.map.call(document.querySelectorAll("td"), function (td) {
      return {text: td.textContent, align: getComputedStyle(td).textAlign, code: td.querySelectorAll("code").length};
    });
    var titles = Array.prototype.map.call(document.querySelectorAll("h1, h2, h3, caption, figcaption, img"), function (e) {
      return e.tagName === "IMG" ? e.alt : e.textContent;
    });
    var out = document.createElement("pre");
    out.id = "snowbench-verdict";
    out.textContent = JSON.stringify({images: imgs, tables: document.querySelectorAll("table").length,
      rows: document.querySelectorAll("table tr").length, console: log.console, errors: log.errors,
      cells: cells, titles: titles});
    document.body.appendChild(out);
  });
})();
</script>"""


def _chromium() -> str:
    for name in _BINARIES:
        path = shutil.which(name)
        if path:
            return path
    allowed = (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get")
               and not os.environ.get("SNOWBENCH_NO_BROWSER_INSTALL"))
    if not allowed:
        pytest.skip(f"headless Chromium not found; install it with `{INSTALL_CMD}` (as root; "
                    f"else `sudo {INSTALL_CMD}`)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    try:
        proc = subprocess.run(["apt-get", "install", "-y", "-qq", "chromium"], capture_output=True, text=True,
                              env=env, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.skip(f"installing Chromium took over 5 minutes; install it with `{INSTALL_CMD}`")
    if proc.returncode != 0:
        pytest.skip(f"could not install Chromium ({proc.stderr.strip().splitlines()[-1:] or '?'}); "
                    f"install it with `{INSTALL_CMD}`")
    path = shutil.which("chromium")
    if not path:
        pytest.skip(f"Chromium not on PATH after installing; install it with `{INSTALL_CMD}`")
    return path


def _load_in_chromium(browser: str, html_path: Path, tmp_path: Path) -> tuple[dict, list[str]]:
    text = html_path.read_text(encoding="utf-8")
    probed = tmp_path / ("probed-" + html_path.name)
    probed.write_text(re.sub(r"<head>", "<head>" + _PROBE, text, count=1), encoding="utf-8")
    assert "snowbench-verdict" in probed.read_text(encoding="utf-8"), "report.html has no <head>"
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--disable-extensions", f"--user-data-dir={tmp_path / 'profile'}",
           "--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000", "--dump-dom", probed.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r'<pre id="snowbench-verdict">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"the page never finished loading in Chromium; stderr: {proc.stderr[-1500:]}"
    import html as _html

    verdict = json.loads(_html.unescape(m.group(1)))
    # Chromium prints the page's console messages as `CONSOLE(...)` / `Console ...` log lines.
    console = [ln for ln in proc.stderr.splitlines() if re.search(r"CONSOLE\(|:CONSOLE|Uncaught", ln)]
    return verdict, console


@pytest.fixture(scope="module")
def browser():
    return _chromium()


@pytest.mark.slow
def test_fresh_report_renders_in_chromium(browser, tmp_path):
    run = reportkit.write_run(tmp_path / "run")
    res = build_report([run], tmp_path / "r", n_resamples=50, quiet=True, html=True)
    html_path = Path(res["html"])
    n_img = html_path.read_text(encoding="utf-8").count("<img")
    n_tables = html_path.read_text(encoding="utf-8").count("<table")
    assert n_img >= 3 and n_tables >= 2
    verdict, console = _load_in_chromium(browser, html_path, tmp_path)
    assert len(verdict["images"]) == n_img
    broken = [im for im in verdict["images"] if not (im["complete"] and im["w"] > 0 and im["h"] > 0)]
    assert not broken, broken
    assert verdict["tables"] == n_tables and verdict["rows"] > n_tables
    assert verdict["errors"] == [] and verdict["console"] == [], verdict
    assert console == [], console


HASH_KEY = "toy-1a2b3c"


def _run_with_hash_key_and_threads(path: Path) -> Path:
    """A reportkit run whose labelled dataset has a hash-style key and a root (title: "toy
    (toy-root)"), nested thread settings and a real command line, as runs of `snowbench run` do."""
    run = reportkit.write_run(path)
    for name in ("records.csv", "range_bins.csv"):
        df = pd.read_csv(run / name)
        df["dataset_key"] = df["dataset_key"].replace({"toy": HASH_KEY})
        df.to_csv(run / name, index=False)
    for sub in ("arrays", "scores"):
        if (run / sub / "toy").exists():
            (run / sub / "toy").rename(run / sub / HASH_KEY)
    man = json.loads((run / "manifest.json").read_text())
    man["datasets"][HASH_KEY] = dict(man["datasets"].pop("toy"), params={"root": "/data/somewhere/toy-root"})
    man["threads"] = {"affinity": 2, "cpu_count": 2, "policy": {"usable_cores": 2, "workers": 1,
                                                                "learned_filter_default_threads": 2}}
    man["command"] = "snowbench run --filters lowint --dataset toy"
    (run / "manifest.json").write_text(json.dumps(man))
    return run


@pytest.mark.slow
def test_report_cells_and_titles_read_well_in_chromium(browser, tmp_path, monkeypatch):
    """Issue 26: no raw Python dict or Markdown backticks in cells, text left / numbers right,
    the command as code, and no dataset hash key in any heading, caption or figure title."""
    from snowbench.report import plots

    fig_titles = []
    for fn in ("pr_scatter", "fbeta_vs_hz", "range_bin_plot", "per_scan_plot", "pr_curve_plot"):
        orig = getattr(plots, fn)

        def wrapped(*a, _orig=orig, **kw):
            fig_titles.append(kw.get("title", ""))
            return _orig(*a, **kw)
        monkeypatch.setattr(plots, fn, wrapped)
    run = _run_with_hash_key_and_threads(tmp_path / "run")
    res = build_report([run], tmp_path / "r", n_resamples=50, quiet=True, html=True)
    verdict, console = _load_in_chromium(browser, Path(res["html"]), tmp_path)
    assert verdict["errors"] == [] and console == []
    texts = [c["text"] for c in verdict["cells"]]
    assert not [t for t in texts if "{'" in t or "': " in t or "`" in t], texts
    threads = [c for c in verdict["cells"] if "usable of 2 CPUs" in c["text"]]
    assert threads and threads[0]["align"] in ("left", "start")
    cmd = [c for c in verdict["cells"] if c["text"].startswith("snowbench run --filters lowint")]
    assert cmd and cmd[0]["code"] == 1 and cmd[0]["align"] in ("left", "start")
    numbers = [c for c in verdict["cells"] if re.fullmatch(r"\d+\.\d{3}", c["text"].strip())]
    assert numbers and all(c["align"] == "right" for c in numbers)
    assert any("toy (toy-root)" in t for t in verdict["titles"]), verdict["titles"]
    assert not [t for t in verdict["titles"] if HASH_KEY in t], verdict["titles"]
    assert fig_titles and not [t for t in fig_titles if HASH_KEY in t], fig_titles


def test_probe_sees_a_broken_image(browser, tmp_path):
    """The check can fail: a page with a missing image and a console error is caught."""
    page = tmp_path / "bad.html"
    page.write_text("<!DOCTYPE html><html><head><meta charset='utf-8'></head><body><table><tr><td>1</td></tr>"
                    "</table><img src='missing.png'><script>console.error('boom')</script></body></html>")
    verdict, console = _load_in_chromium(browser, page, tmp_path)
    assert any("boom" in c for c in console), console  # Chromium's own console log is read too
    assert verdict["images"] and verdict["images"][0]["w"] == 0
    assert any("boom" in c for c in verdict["console"])
    assert any("IMG failed" in e for e in verdict["errors"])
