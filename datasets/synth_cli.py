"""``snowbench synth``: write synthetic snowfall scans in the SemanticKITTI layout."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from snowbench.sensors import PROFILES

from .synth_generator import DEFAULT_SNOWFALL_MMH, MIN_SNOWFALL_MMH
from .synth_scan import write_semantickitti

__all__ = ["synth_main"]


def _int_at_least(low: int, what: str):
    """argparse type: a whole number >= ``low``, with a one-line message naming ``what``."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = None
        if v is None or v < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive whole number")
_seed = _int_at_least(0, "a whole number >= 0")


def _rate(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a snowfall rate in mm/h, got {s!r}") from None
    if not np.isfinite(v) or v < 0 or v > 100 or 0 < v < MIN_SNOWFALL_MMH:
        raise argparse.ArgumentTypeError(f"snowfall rate must be 0 or between {MIN_SNOWFALL_MMH:g} and 100 mm/h, got {s!r}")
    return v


class _OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad value in one line (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def synth_main(argv: list[str] | None = None) -> int:
    """``snowbench synth``: write synthetic snowfall scans in the SemanticKITTI layout."""
    ap = _OneLineParser(
        prog="snowbench synth",
        description="Generate physically based synthetic snowfall LiDAR scans (SemanticKITTI layout: "
                    "sequences/SS/velodyne/NNNNNN.bin + labels/NNNNNN.label; 110 = falling snow, "
                    "111 = accumulated snow).")
    ap.add_argument("--out", required=True, help="output folder (created; sequences/ goes inside)")
    ap.add_argument("--scans", type=_positive_int, default=10, help="scans per snowfall rate (default 10)")
    ap.add_argument("--snowfall-mmh", type=_rate, nargs="+", default=[DEFAULT_SNOWFALL_MMH],
                    help="snowfall rate(s) in mm/h liquid water; one sequence per rate (default 1.0)")
    ap.add_argument("--sensor", choices=sorted(PROFILES), default="wads64", help="sensor profile (default wads64)")
    ap.add_argument("--seed", type=_seed, default=0, help="base seed, a whole number >= 0 (default 0)")
    ap.add_argument("--dual-returns", choices=["auto", "on", "off"], default="auto",
                    help="dual returns with exact duplicates (auto = the sensor's mode)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad value (2, message already printed)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"snowbench synth: error: --out {out} exists and is not a folder", file=sys.stderr)
        return 2
    dual = {"auto": None, "on": True, "off": False}[args.dual_returns]
    try:
        paths = write_semantickitti(out, args.scans, args.snowfall_mmh, args.sensor, args.seed, dual)
    except (OSError, ValueError) as exc:
        print(f"snowbench synth: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(paths)} scans to {out / 'sequences'} ({args.sensor}, snowfall "
          f"{', '.join(f'{r:g}' for r in args.snowfall_mmh)} mm/h, seed {args.seed})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(synth_main())
