"""The demo plugin's trainer and subcommand (entry points ``snowbench.trainers`` and
``snowbench.commands``): what a third-party learned method adds to the CLI."""

import argparse
import json

import numpy as np


def train_main(argv=None) -> int:
    """``snowbench train demo_low_intensity``: choose max_intensity from unlabelled points."""
    ap = argparse.ArgumentParser(prog="snowbench train demo_low_intensity")
    ap.add_argument("--scans", type=int, default=2, help="demo scans to read")
    ap.add_argument("--out", required=True, help="JSON file of the learned parameters")
    args = ap.parse_args(argv)
    from snowbench_demo_plugin import DemoDataset

    ds = DemoDataset(n_scans=args.scans)
    intensity = np.concatenate([ds.load(i).intensity_as("raw255") for i in range(len(ds))])
    params = {"max_intensity": float(np.quantile(intensity, 0.2))}  # darkest fifth: "snow"
    with open(args.out, "w") as fh:
        json.dump({"params": params, "scans": ds.scan_ids()}, fh)
    print(f"trained on {len(ds)} scans: {params}")
    return 0


def stats_main(argv=None) -> int:
    """``snowbench demo-stats``: point counts of the demo dataset's scans."""
    ap = argparse.ArgumentParser(prog="snowbench demo-stats")
    ap.add_argument("--scans", type=int, default=2)
    args = ap.parse_args(argv)
    from snowbench_demo_plugin import DemoDataset

    ds = DemoDataset(n_scans=args.scans)
    for i, sid in enumerate(ds.scan_ids()):
        print(f"{sid} {len(ds.load(i))} points")
    return 0
