"""Tables and documents: one block list rendered to Markdown, self-contained HTML, LaTeX, CSV.

A :class:`Table` holds display text *and* the numeric value of each cell, so "best per column"
is decided on numbers (ties all marked) and rendered as bold in every format.
"""

from __future__ import annotations

import base64
import html
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Col", "Table", "Doc", "fmt", "fmt_pm", "fmt_ci"]

NA = "n/a"
_NUMBER_TEXT = re.compile(r"^[-+−]?(\d|\.\d)")  # cell text that starts with a number


def _isnum(x) -> bool:
    try:
        return not math.isnan(float(x))
    except (TypeError, ValueError):
        return False


def fmt(x, digits: int = 3) -> str:
    return f"{float(x):.{digits}f}" if _isnum(x) else NA


def fmt_pm(mean, std, digits: int = 3) -> str:
    return f"{fmt(mean, digits)} ± {fmt(std, digits)}" if _isnum(mean) else NA


def fmt_ci(v, lo, hi, digits: int = 3) -> str:
    if not _isnum(v):
        return NA
    if not (_isnum(lo) and _isnum(hi)):
        return fmt(v, digits)
    return f"{fmt(v, digits)} [{fmt(lo, digits)}, {fmt(hi, digits)}]"


@dataclass
class Col:
    name: str
    best: str | None = None  # "max", "min" or None (not ranked)
    latex: str | None = None  # header text in LaTeX (defaults to name)
    align: str | None = None  # "l" or "r"; None: right when the column holds a number, else left
    code: bool = False        # cells are code/commands: `x` in Markdown, <code> in HTML, \texttt in LaTeX


@dataclass
class Table:
    cols: list[Col]
    rows: list[list[tuple[str, float | None]]] = field(default_factory=list)  # (text, value)
    caption: str = ""
    notes: list[str] = field(default_factory=list)

    def add(self, cells: list) -> None:
        row = []
        for c in cells:
            row.append(c if isinstance(c, tuple) else (str(c), None))
        self.rows.append(row)

    def best_mask(self) -> list[list[bool]]:
        marks = [[False] * len(self.cols) for _ in self.rows]
        for j, col in enumerate(self.cols):
            if col.best not in ("max", "min"):
                continue
            vals = [r[j][1] for r in self.rows]
            nums = [float(v) for v in vals if _isnum(v)]
            if len(nums) < 2:
                continue
            target = max(nums) if col.best == "max" else min(nums)
            for i, v in enumerate(vals):
                # Ties within display precision are marked alike.
                if _isnum(v) and abs(float(v) - target) <= 1e-12 * max(1.0, abs(target)):
                    marks[i][j] = True
        return marks

    def aligns(self) -> list[str]:
        """"l" or "r" per column: the column's own, else the first column and text columns left,
        columns holding a number (or only n/a) right."""
        out = []
        for j, c in enumerate(self.cols):
            if c.align in ("l", "r"):
                out.append(c.align)
            elif j == 0 or c.code:
                out.append("l")
            else:
                numeric = any(_isnum(r[j][1]) or _NUMBER_TEXT.match(r[j][0]) for r in self.rows) \
                    or all(r[j][0] in (NA, "") for r in self.rows)
                out.append("r" if numeric else "l")
        return out

    # ---- renderers ------------------------------------------------------------------------
    def text(self) -> str:
        """Plain aligned text (terminal tables), no markup."""
        header = [c.name for c in self.cols]
        rows = [[t for t, _ in r] for r in self.rows]
        widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(header)]
        al = self.aligns()

        def line(cells):
            return "  ".join(c.ljust(w) if a == "l" else c.rjust(w) for c, w, a in zip(cells, widths, al, strict=True)).rstrip()

        return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])

    def markdown(self) -> str:
        marks = self.best_mask()
        out = ["| " + " | ".join(c.name for c in self.cols) + " |",
               "|" + "|".join(":--" if a == "l" else "--:" for a in self.aligns()) + "|"]
        for row, mk in zip(self.rows, marks, strict=True):
            cells = []
            for (t, _), m, c in zip(row, mk, self.cols, strict=True):
                t = f"`{t}`" if c.code and t else t
                cells.append(f"**{t}**" if m else t)
            out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        return "\n".join(out)

    def html(self) -> str:
        marks = self.best_mask()
        al = self.aligns()
        head = "".join(f"<th class=\"{'num' if a == 'r' else 'txt'}\">{html.escape(c.name)}</th>"
                       for c, a in zip(self.cols, al, strict=True))
        body = []
        for row, mk in zip(self.rows, marks, strict=True):
            tds = []
            for (t, _), m, c, a in zip(row, mk, self.cols, al, strict=True):
                inner = f"<code>{html.escape(t)}</code>" if c.code and t else html.escape(t)
                if m:
                    inner = f"<b>{inner}</b>"
                cls = " ".join(x for x in ("best" if m else "", "num" if a == "r" else "txt") if x)
                tds.append(f"<td class=\"{cls}\">{inner}</td>")
            body.append(f"<tr>{''.join(tds)}</tr>")
        cap = f"<caption>{html.escape(self.caption)}</caption>" if self.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"

    def latex(self, label: str = "") -> str:
        marks = self.best_mask()

        def esc(s: str) -> str:
            s = s.replace("\\", r"\textbackslash{}")
            for a, b in (("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("±", r"$\pm$"),
                         ("†", r"$^\dagger$"), ("‡", r"$^\ddagger$"), ("§", r"\S{}"),
                         ("Δ", r"$\Delta$"), ("β", r"$\beta$")):
                s = s.replace(a, b)
            return s

        lines = [r"\begin{table}[t]", r"\centering", rf"\caption{{{esc(self.caption)}}}" if self.caption else "",
                 r"\begin{tabular}{|" + "|".join(["l"] + ["c"] * (len(self.cols) - 1)) + "|}", r"\hline",
                 " & ".join(rf"\textbf{{{esc(c.latex or c.name)}}}" for c in self.cols) + r" \\", r"\hline"]
        for row, mk in zip(self.rows, marks, strict=True):
            cells = [rf"\texttt{{{esc(t)}}}" if c.code and t else esc(t) for (t, _), c in zip(row, self.cols, strict=True)]
            lines.append(" & ".join(rf"\textbf{{{t}}}" if m else t for t, m in zip(cells, mk, strict=True)) + r" \\")
        lines += [r"\hline", r"\end{tabular}"]
        if label:
            lines.append(rf"\label{{{label}}}")
        lines.append(r"\end{table}")
        return "\n".join(x for x in lines if x) + "\n"

    def csv(self) -> str:
        """CSV with the display text, plus a ``best`` column naming the columns where the
        row is best (numbers are in the companion ``*_summary.csv``)."""
        import csv
        import io

        marks = self.best_mask()
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow([c.name for c in self.cols] + ["best"])
        for row, mk in zip(self.rows, marks, strict=True):
            w.writerow([t for t, _ in row] + [";".join(c.name for c, m in zip(self.cols, mk, strict=True) if m)])
        return buf.getvalue()


@dataclass
class Doc:
    """A report as a list of blocks: ("h", level, text), ("p", text), ("table", Table),
    ("img", path, caption), ("list", [items])."""

    title: str
    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def items(self, items: list[str]):
        if items:
            self.blocks.append(("list", list(items)))

    def table(self, t: Table):
        self.blocks.append(("table", t))

    def img(self, path: Path, caption: str):
        self.blocks.append(("img", Path(path), caption))

    def markdown(self, base: Path) -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "h":
                out += ["#" * b[1] + " " + b[2], ""]
            elif b[0] == "p":
                out += [b[1], ""]
            elif b[0] == "list":
                out += [f"- {x}" for x in b[1]] + [""]
            elif b[0] == "table":
                t = b[1]
                if t.caption:
                    out += [f"*{t.caption}*", ""]
                out += [t.markdown(), ""]
                out += [f"> {n}" for n in t.notes] + ([""] if t.notes else [])
            elif b[0] == "img":
                # Relative to the report's folder (not the working directory), so the links work
                # wherever the folder is opened or moved.
                rel = Path(os.path.relpath(Path(b[1]).resolve(), Path(base).resolve()))
                out += [f"![{b[2]}]({rel.as_posix()})", "", f"*{b[2]}*", ""]
        return "\n".join(out).rstrip() + "\n"

    def html(self) -> str:
        """Self-contained: CSS inline, images as base64 data URIs, no external references."""
        css = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
               "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}"
               "th,td{border:1px solid #bbb;padding:3px 8px;text-align:left;vertical-align:top}"
               ".num{text-align:right;white-space:nowrap}td.best{background:#e8f4e8}"
               "code{font-size:0.85em;word-break:break-all}"
               "caption{caption-side:top;text-align:left;font-style:italic;padding:4px 0}"
               "figure{margin:1em 0}img{max-width:100%}figcaption{font-style:italic;color:#555}"
               ".note{color:#555;font-size:0.9em}")
        out = ["<!DOCTYPE html>", "<html><head><meta charset=\"utf-8\">",
               f"<title>{html.escape(self.title)}</title><style>{css}</style></head><body>",
               f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            if b[0] == "h":
                lv = min(6, b[1])
                out.append(f"<h{lv}>{html.escape(b[2])}</h{lv}>")
            elif b[0] == "p":
                out.append(f"<p>{_inline(b[1])}</p>")
            elif b[0] == "list":
                out.append("<ul>" + "".join(f"<li>{_inline(x)}</li>" for x in b[1]) + "</ul>")
            elif b[0] == "table":
                out.append(b[1].html())
                out += [f"<p class=\"note\">{_inline(n)}</p>" for n in b[1].notes]
            elif b[0] == "img":
                data = base64.b64encode(Path(b[1]).read_bytes()).decode("ascii")
                out.append(f"<figure><img alt=\"{html.escape(b[2])}\" src=\"data:image/png;base64,{data}\">"
                           f"<figcaption>{html.escape(b[2])}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out) + "\n"


def _inline(text: str) -> str:
    """Escape, then render the two Markdown bits the report uses: **bold** and `code`."""
    import re

    s = html.escape(text)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    s = re.sub(r"`(.+?)`", r"<code>\1</code>", s)
    return s
