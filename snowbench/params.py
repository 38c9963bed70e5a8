"""One parser for ``KEY=VALUE`` options (``--set``, ``--dataset-param``, ``--train-param``).

Values become bool/None/int/float where they plainly are one; zero-padded digit strings such as
frame ids (``042231``) stay strings (YAML would read them as octal numbers), a flat ``[a, b]``
is a list of values read by the same rules, and other ``[...]`` or ``{...}`` text is read as
YAML. Everything else stays a string; the receiving
filter or dataset validates it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from snowbench.errors import ConfigError

__all__ = ["parse_value", "parse_key_values", "parse_overrides"]

_INT = re.compile(r"[+-]?(0|[1-9][0-9]*)")
_FLOAT = re.compile(r"[+-]?(\d+\.\d*|\.\d+|\d+)([eE][+-]?\d+)?|[+-]?(inf|nan)", re.IGNORECASE)


def parse_value(text: str) -> Any:
    """``"2.5"`` → 2.5, ``"3"`` → 3, ``"042231"`` → ``"042231"``, ``"true"`` → True, ``"[1, 2]"`` → [1, 2]."""
    t = text.strip()
    low = t.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null", "~"):
        return None
    if _INT.fullmatch(t):
        return int(t)
    if _FLOAT.fullmatch(t) and not t.lstrip("+-").isdigit():
        return float(t)
    if t.startswith("[") and t.endswith("]") and "[" not in t[1:-1]:
        # A flat list: each item by these same rules (YAML would read 042231 as octal).
        inner = t[1:-1].strip()
        return [parse_value(x) for x in inner.split(",")] if inner else []
    if t[:1] in "[{":
        import yaml

        try:
            return yaml.safe_load(t)
        except yaml.YAMLError:
            return t
    return t


def parse_key_values(items: Sequence[str] | None, *, option: str = "--dataset-param") -> dict:
    """``["root=/data", "frames=042223,042224", "n=3"]`` → ``{"root": "/data", "frames": "042223,042224", "n": 3}``.

    Raises ``ValueError`` naming the option for an item without ``=``, an empty value or a
    repeated key.
    """
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise ConfigError(f"malformed parameter {item!r} ({option}): expected KEY=VALUE")
        if key in out:
            raise ConfigError(f"{option} {item!r}: {key!r} given twice")
        out[key] = parse_value(value)
    return out


def parse_overrides(items: Sequence[str] | None, *, option: str = "--set") -> dict[str, dict]:
    """``["dror.radius_multiplier=2.5"]`` → ``{"dror": {"radius_multiplier": 2.5}}``."""
    out: dict[str, dict] = {}
    for item in items or ():
        key, eq, value = item.partition("=")
        name, dot, param = key.strip().partition(".")
        if not eq or not dot or not name or not param or not value.strip():
            raise ConfigError(f"malformed parameter {item!r} ({option}): expected FILTER.PARAM=VALUE, e.g. dror.radius_multiplier=2.5")
        if param in out.get(name, {}):
            raise ConfigError(f"{option} {item!r}: {name}.{param} given twice")
        out.setdefault(name, {})[param] = parse_value(value)
    return out
