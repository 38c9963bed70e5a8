"""LiSnowNet ``predict_snow`` time on a wads-mini frame: two checkouts (or weights) side by side.

Each round runs one short subprocess per variant (alternating, so machine load hits both alike);
each subprocess loads the filter, warms up, then times ``predict_snow`` ``--repeats`` times with
1 torch thread and prints the median. The table reports the median over rounds of both and the
ratio. Usage::

    nice .venv/bin/python benchmarks/lisnownet_speed_ab.py --before /work/main --rounds 3
    nice .venv/bin/python benchmarks/lisnownet_speed_ab.py --weights-b filters/weights/new.pt

``--before`` is a checkout with its own ``.venv`` (its code and shipped weights are timed as
"before"); without it both variants use this checkout, with ``--weights-a``/``--weights-b``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FRAME = REPO.parent / "shared" / "data" / "wads-mini"

SNIPPET = r"""
import json, sys, time, statistics
import snowbench
ds = snowbench.create_dataset("wads", root=sys.argv[1], frames="042231")
scan = ds.load(0)
kw = {"threads": 1} | ({"weights": sys.argv[3]} if sys.argv[3] else {})
f = snowbench.create_filter("lisnownet", **kw)
f.prepare()
for _ in range(2):
    f.predict_snow(scan)
ts = []
for _ in range(int(sys.argv[2])):
    t = time.perf_counter(); f.predict_snow(scan); ts.append((time.perf_counter() - t) * 1e3)
print(json.dumps({"median_ms": statistics.median(ts), "min_ms": min(ts), "n_points": len(scan)}))
"""


def _time(repo: Path, weights: str, repeats: int, root: Path) -> dict:
    py = repo / ".venv" / "bin" / "python"
    out = subprocess.run([str(py), "-c", SNIPPET, str(root), str(repeats), weights], capture_output=True, text=True,
                         cwd=repo, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", default=None, help="checkout timed as 'before' (default: this one)")
    p.add_argument("--weights-a", default="", help="weights for the 'before' variant (default: its shipped ones)")
    p.add_argument("--weights-b", default="", help="weights for the 'after' variant (default: the shipped ones)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--root", default=str(FRAME))
    args = p.parse_args(argv)
    a_repo = Path(args.before).resolve() if args.before else REPO
    a, b = [], []
    for _ in range(args.rounds):
        a.append(_time(a_repo, args.weights_a, args.repeats, Path(args.root).resolve()))
        b.append(_time(REPO, args.weights_b, args.repeats, Path(args.root).resolve()))
    ma = statistics.median(r["median_ms"] for r in a)
    mb = statistics.median(r["median_ms"] for r in b)
    print(f"| variant | predict_snow ms (median of {args.rounds} rounds of {args.repeats}) | min ms |")
    print("|---|---|---|")
    print(f"| before ({a_repo.name}{', ' + args.weights_a if args.weights_a else ''}) | {ma:.1f} | {min(r['min_ms'] for r in a):.1f} |")
    print(f"| after ({REPO.name}{', ' + args.weights_b if args.weights_b else ''}) | {mb:.1f} | {min(r['min_ms'] for r in b):.1f} |")
    print(f"after / before = {mb / ma:.3f} ({a[0]['n_points']} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
