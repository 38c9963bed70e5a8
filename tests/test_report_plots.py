"""PR curves from stored score samples/histograms against scikit-learn; Pareto front by brute force."""


import numpy as np
import pytest

from snowbench.report.plots import pareto_front, pr_curve_from_samples


def test_pr_curve_from_samples_matches_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    label = (rng.random(3000) < 0.2).astype(np.int8)
    score = np.round(rng.normal(label * 1.5, 1.0), 2)  # rounding makes ties, as real scores have
    label[:50] = -1  # ignored points are skipped
    p, r = pr_curve_from_samples(score, label)
    keep = label >= 0
    sp, sr, _ = metrics.precision_recall_curve(label[keep], score[keep])
    # sklearn lists thresholds ascending and appends (P=1, R=0); ours are descending.
    assert np.allclose(p, sp[:-1][::-1]) and np.allclose(r, sr[:-1][::-1])


def test_weights_undo_subsampling():
    """Keep every snow point but a quarter of the others (weight 4): the weighted curve must
    match the full one, the unweighted one must not (precision inflated)."""
    rng = np.random.default_rng(1)
    label = (rng.random(40000) < 0.1).astype(np.int8)
    score = rng.normal(label, 1.0).astype(np.float32)
    neg = np.flatnonzero(label == 0)
    take = np.sort(np.r_[np.flatnonzero(label == 1), rng.choice(neg, neg.size // 4, replace=False)])
    w = np.where(label[take] == 1, 1.0, neg.size / (neg.size // 4))
    p_full, r_full = pr_curve_from_samples(score, label)
    p_w, r_w = pr_curve_from_samples(score[take], label[take], w)
    p_u, r_u = pr_curve_from_samples(score[take], label[take])
    for rec in (0.3, 0.5, 0.8):
        ref = p_full[np.searchsorted(r_full, rec)]
        assert abs(p_w[np.searchsorted(r_w, rec)] - ref) < 0.02
        assert p_u[np.searchsorted(r_u, rec)] - ref > 0.1


def test_pr_curve_of_a_sample_without_scored_points_is_empty():
    p, r = pr_curve_from_samples(np.array([0.2, 0.9], np.float32), np.array([-1, -1], np.int8))
    assert p.size == 0 and r.size == 0
    p, r = pr_curve_from_samples(np.empty(0, np.float32), np.empty(0, np.int8), np.empty(0, np.float32))
    assert p.size == 0 and r.size == 0


def test_pareto_front_matches_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(50):
        x, y = rng.random(8), rng.random(8)
        x[rng.integers(8)] = np.nan
        brute = [i for i in range(8) if np.isfinite(x[i]) and not any(
            np.isfinite(x[j]) and x[j] >= x[i] and y[j] >= y[i] and (x[j] > x[i] or y[j] > y[i])
            for j in range(8))]
        assert sorted(pareto_front(x, y)) == sorted(brute)


def test_legends_sit_outside_the_axes_and_coincident_points_are_told_apart(tmp_path, monkeypatch):
    """Issue 26: the F-vs-Hz legend covered points; two methods at one point hid each other."""
    import numpy as np

    from snowbench.report import plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, dpi=None: figs.append(fig) or path)
    labels = [f"method {i}" for i in range(6)]
    p = np.array([0.1, 0.5, 0.5, 0.9, 0.2, 0.05])
    r = np.array([0.1, 0.7, 0.7, 0.9, 0.05, 0.02])
    plots.pr_scatter(labels, p, r, tmp_path / "a.png")
    plots.fbeta_vs_hz(labels, p, np.array([1, 10, 10, 100, 1000, 3]), 1.0, tmp_path / "b.png")
    for fig in figs:
        fig.canvas.draw()
        ax = fig.axes[0]
        box = ax.get_legend().get_window_extent()
        assert box.x0 >= ax.get_window_extent().x1  # right of the axes: covers no point
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "method 1 (same point as method 2; drawn side by side)" in legend
    assert plots.coincident_offsets(r, p) == [0.0, -3.5, 3.5, 0.0, 0.0, 0.0]
