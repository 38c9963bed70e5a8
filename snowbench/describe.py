"""``snowbench describe NAME``: a filter's or dataset's parameters and card.

Parameters are the constructor's keyword arguments with their defaults; type, unit and
meaning come from the class docstring's numpydoc ``Parameters`` section, so the text is the
one the code carries (a parameter missing there is printed as undocumented).
"""

from __future__ import annotations

import inspect
import re

__all__ = ["parse_parameters", "describe", "describe_main"]

# Units as the docstrings write them, and the name suffixes the project uses for them.
_UNIT_WORDS = (("unitless", "unitless"), ("metres", "m"), ("meters", "m"), ("degrees", "deg"),
               ("radians", "rad"), ("seconds", "s"))
_UNIT_SUFFIXES = {"_m": "m", "_deg": "deg", "_rad": "rad", "_s": "s", "_ms": "ms", "_hz": "Hz"}


def parse_parameters(doc: str | None) -> dict[str, dict]:
    """``{name: {"type": str, "text": str}}`` from the numpydoc ``Parameters`` section of ``doc``.

    ``a, b : int`` documents both names. The section ends at the next underlined heading or at
    a line indented less than its entries.
    """
    lines = inspect.cleandoc(doc or "").splitlines()
    out: dict[str, dict] = {}
    i = 0
    while i < len(lines) - 1:
        if lines[i].strip() == "Parameters" and set(lines[i + 1].strip()) == {"-"}:
            break
        i += 1
    else:
        return out
    base = len(lines[i]) - len(lines[i].lstrip())
    names: list[str] = []
    for j in range(i + 2, len(lines)):
        line = lines[j]
        if j + 1 < len(lines) and line.strip() and set(lines[j + 1].strip()) == {"-"} and len(lines[j + 1].strip()) >= 3:
            break  # the next section
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if indent < base:
            break
        if indent == base:
            head, _, typ = line.strip().partition(" : ")
            names = [n.strip() for n in head.split(",") if n.strip()]
            for n in names:
                out[n] = {"type": typ.strip(), "text": ""}
        else:
            for n in names:
                out[n]["text"] = (out[n]["text"] + " " + line.strip()).strip()
    return out


def _first_sentence(text: str, limit: int = 100) -> str:
    """Up to the first full stop outside brackets, cut to ``limit`` characters."""
    text = re.sub(r"``([^`]*)``", r"\1", text)
    depth, end = 0, len(text)
    for i, ch in enumerate(text):
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "." and depth <= 0 and (i + 1 == len(text) or text[i + 1] == " "):
            end = i
            break
    s = text[:end]
    return s if len(s) <= limit else s[: limit - 1].rstrip() + "…"


def _unit(name: str, text: str) -> str:
    """From the name's suffix (``_m``, ``_deg``), else a unit word in the first sentence."""
    for suffix, unit in _UNIT_SUFFIXES.items():
        if name.endswith(suffix):
            return unit
    low = _first_sentence(text, 10_000).lower()
    for word, unit in _UNIT_WORDS:
        if re.search(rf"\b{word}\b", low):
            return unit
    return ""


def _left_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*map(str, r)).rstrip() for r in rows]
    return "\n".join("  " + ln.rstrip() for ln in lines)


def _registry_entry(name: str):
    from snowbench.registry import UnknownNameError, datasets, filters

    for kind, reg in (("filter", filters), ("dataset", datasets)):
        if name in reg:
            return kind, reg.get(name)
    try:
        filters.entry(name)  # unknown: the registry's "Did you mean" message
    except UnknownNameError as exc:
        raise UnknownNameError(f"{exc} (nor a dataset: see `snowbench list`)") from None
    return "filter", filters.get(name)


def describe(name: str) -> str:
    """The text ``snowbench describe NAME`` prints."""
    kind, cls = _registry_entry(name)
    rows = _parameter_rows(cls)
    card = getattr(cls, "card", None)
    head = f"{kind} {name}: {getattr(card, 'title', '') or cls.__name__}  ({cls.__module__}.{cls.__name__})"
    out = [head, ""]
    if rows:
        out += ["parameters (default as constructed; full text: the class docstring):",
                _left_table(["Parameter", "Default", "Type", "Unit", "Meaning"], rows)]
    else:
        out.append("parameters: none")
    if card is not None:
        out += ["", "card:"]
        out += [f"  {k:<15} {v}" for k, v in _card_fields(kind, card) if v not in ("", None)]
        if kind == "filter":
            out += _seen_lines(card)
    return "\n".join(out)


def _parameter_rows(cls) -> list[list[str]]:
    """One row per constructor parameter: name, default, type, unit, first sentence of its doc."""
    docs = parse_parameters(cls.__doc__)
    rows = []
    for p in inspect.signature(cls.__init__).parameters.values():
        if p.name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        d = docs.get(p.name)
        default = "(required)" if p.default is inspect.Parameter.empty else repr(p.default)
        if d is None:
            rows.append([p.name, default, "", "", "(undocumented)"])
        else:
            rows.append([p.name, default, d["type"], _unit(p.name, d["text"]), _first_sentence(d["text"])])
    return rows


def _card_fields(kind: str, card) -> list[tuple[str, str]]:
    """(label, value) of the card lines a filter's or dataset's card shows."""
    fields = [("citation", card.citation), ("official code", getattr(card, "code", "")),
              ("license", getattr(card, "license", ""))]
    if kind == "filter":
        fields += [("family", card.family), ("inputs", ", ".join(("xyz", *card.inputs))),
                   ("deterministic", "yes" if card.deterministic else "no"),
                   ("devices", ", ".join(card.devices)),
                   ("needs training", "yes (shipped or given weights)" if card.requires_training else "no"),
                   ("training data", ", ".join(card.training_datasets) or "none")]
    else:
        fields += [("sensor", getattr(card, "sensor", "")),
                   ("labels", "yes" if getattr(card, "has_labels", False) else "no")]
    fields.append(("notes", getattr(card, "notes", "")))
    return fields


def _seen_lines(card) -> list[str]:
    """The "seen data" lines of a filter's card: which scans chose a default."""
    seen = list(getattr(card, "seen_data", ()) or ())
    if not seen:
        return ["  seen data       none declared by the card" + (
            " (a checkpoint adds its own record when loaded)" if card.requires_training else "")]
    out = ["  seen data       (scans that chose a default; runs mark rows evaluated on them)"]
    for s in seen:
        ids = s.scan_ids if len(s.scan_ids) <= 4 else (*s.scan_ids[:2], "…", s.scan_ids[-1])
        where = ", ".join(ids)
        if s.sequences:
            where = ", ".join(x for x in (where, "sequences " + ", ".join(s.sequences)) if x)
        what = f" — {s.what}" if s.what else ""
        out.append(f"    {s.role} on {s.read} of {s.dataset} {where}{what}")
    return out


def describe_main(args) -> int:
    print(describe(args.name))
    return 0
