"""The trend figure of ``snowbench history trend`` (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["plot_trend"]


def plot_trend(df, path, reference: str | None = None) -> Path:
    """One line per configuration: the metric of each run in commit order (x: position in
    that order, labelled by commit); with ``reference`` a second panel of the latency ratio.
    Writes a PNG atomically and returns its path."""
    from snowbench.report.plots import _plt, _save

    plt = _plt()
    panels = 2 if reference and "latency_ratio" in df else 1
    fig, axes = plt.subplots(panels, 1, figsize=(8, 3.2 * panels), sharex=True, squeeze=False)
    order = list(dict.fromkeys(df["run_id"]))  # df is in commit order
    pos = {rid: i for i, rid in enumerate(order)}
    for (fk, dk), g in df.groupby(["filter_key", "dataset_key"], sort=True):
        x = [pos[r] for r in g["run_id"]]
        axes[0][0].plot(x, g["value"], marker="o", label=f"{fk} on {dk}")
        if panels == 2:
            axes[1][0].plot(x, g["latency_ratio"], marker="o", label=f"{fk} on {dk}")
    axes[0][0].set_ylabel(str(df["metric"].iloc[0]))
    axes[0][0].legend(fontsize=7)
    if panels == 2:
        axes[1][0].set_ylabel(f"latency / {reference} (same run)")
    labels = {r: c for r, c in zip(df["run_id"], df["commit_short"], strict=True)}
    ax = axes[-1][0]
    ax.set_xticks(range(len(order)))
    ax.set_xticklabels([f"{labels[r]}\n{r[:15]}" for r in order], rotation=30, ha="right", fontsize=7)
    ax.set_xlabel("run, in commit order (commit, run id)")
    axes[0][0].set_title(f"{df['metric'].iloc[0]} per run")
    return _save(fig, Path(path))
