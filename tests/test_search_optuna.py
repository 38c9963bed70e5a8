"""snowbench sweep --search optuna: trials asked in batches, run as ordinary units, told back to a
study kept in the sweep directory; resume after Ctrl-C continues the same study; the same
tune/eval discipline and in-sample markers as grid and random search."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from snowbench.datasets.toy import ToyDataset, make_toy_scan

from snowbench.cli import main
from snowbench.dataset import DatasetCard
from snowbench.errors import ConfigError, MissingDependencyError
from snowbench.registry import datasets as dataset_registry
from snowbench.results import load_run
from snowbench.runner import DatasetSpec, RunInterrupted, SerialExecutor
from snowbench.search_optuna import edge_warnings, optuna_search, search_kind
from snowbench.sweep import Objective, run_sweep

optuna = pytest.importorskip("optuna")


class SplitToy(ToyDataset):
    """Toy scans with two disjoint named splits: ``train`` = scans 0..n-1, ``val`` = n..2n-1."""

    card = DatasetCard(name="test_split_toy", title="Toy with splits", citation="built in", has_labels=True, sensor="wads64")

    def __init__(self, split: str | None = None, n_scans: int = 3, seed: int = 0) -> None:
        self.split = split
        self.n_scans = n_scans
        self.seed = seed

    def _indices(self):
        n = int(self.n_scans)
        return {"train": range(n), "val": range(n, 2 * n)}.get(self.split, range(2 * n))

    def scan_ids(self):
        return [f"toy/{i:03d}" for i in self._indices()]

    def load(self, index):
        i = self._indices()[index]
        return make_toy_scan(seed=self.seed * 1000 + i, source_id=f"toy/{i:03d}")


@pytest.fixture
def split_toy():
    dataset_registry.names()
    dataset_registry.unregister("test_split_toy")
    dataset_registry.register("test_split_toy", SplitToy)
    yield
    dataset_registry.unregister("test_split_toy")


SPACE = ["--range", "dror.radius_multiplier=1.5:4.5", "--grid", "dror.min_neighbors=2,3,4"]


def _argv(out, *extra):
    return ["sweep", "dror", "--dataset", "test_split_toy", "--tune-split", "train", "--eval-split", "val",
            "--search", "optuna", "--trials", "6", "--batch-size", "3", "--seed", "7", *SPACE,
            "--executor", "serial", "--out", str(out), "--quiet", *extra]


def _tune_records(out: Path) -> pd.DataFrame:
    spec = json.loads((out / "sweep.json").read_text())
    return pd.concat([pd.read_csv(out / "tune" / f"batch-{b['index']:03d}" / "records.csv")
                      for b in spec["search"]["batches"]], ignore_index=True)


def _f1_by_key(rec: pd.DataFrame) -> dict:
    s = rec.groupby("filter_key")[["tp", "fp", "fn"]].sum()
    return (2 * s["tp"] / (2 * s["tp"] + s["fp"] + s["fn"])).to_dict()


def _markers(run_dir: Path) -> dict:
    s = load_run(run_dir).summary()
    return dict(zip(s["filter_key"], s["in_sample_marker"], strict=True))


@pytest.mark.slow
def test_optuna_sweep_asks_in_batches_tells_the_study_and_marks_tuning_rows(tmp_path, split_toy, capsys):
    out = tmp_path / "s"
    assert main(_argv(out)) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    spec = json.loads((out / "sweep.json").read_text())
    batches = spec["search"]["batches"]
    assert [len(b["trials"]) for b in batches] == [3, 3] and all(b["told"] for b in batches)
    assert sorted(t for b in batches for t in b["trials"]) == list(range(6))
    # every configuration inside the searched space, run exactly once (defaults included)
    for cfg in spec["configs"][1:]:
        assert 1.5 <= cfg["radius_multiplier"] <= 4.5 and cfg["min_neighbors"] in (2, 3, 4)
    rec = _tune_records(out)
    assert sorted(rec["filter_key"].unique()) == sorted(spec["filter_keys"])
    assert len(rec) == 3 * len(spec["filter_keys"])
    # the study holds each trial's F1, recomputed here from the stored per-scan counts
    f1 = _f1_by_key(rec)
    study = optuna.load_study(study_name="snowbench-sweep",
                              storage=optuna.storages.JournalStorage(
                                  optuna.storages.journal.JournalFileBackend(str(out / "optuna.journal"))))
    trials = study.get_trials()
    assert len(trials) == 6 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    by_number = {t.number: t for t in trials}
    for b in batches:
        for num, ci in zip(b["trials"], b["configs"], strict=True):
            assert by_number[num].value == pytest.approx(f1[spec["filter_keys"][ci]])
            assert by_number[num].params["min_neighbors"] == spec["configs"][ci]["min_neighbors"]
    assert spec["chosen"]["filter_key"] == max(f1, key=f1.get)
    assert f"objective {max(f1.values()):.3f}" in text
    # tuning rows marked †, the held-out rows not
    for b in batches:
        assert set(_markers(out / "tune" / f"batch-{b['index']:03d}").values()) == {"†"}
    assert set(_markers(out / "eval").values()) == {""}
    assert (out / "plots" / "objective_vs_radius_multiplier.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_interrupted_optuna_sweep_resumes_the_same_study_to_the_uninterrupted_result(tmp_path, split_toy, capsys):
    kw = dict(filter_name="dror", dataset=DatasetSpec.of("test_split_toy"), tune_split="train", eval_split="val",
              configs=[], objective=Objective("f1"),
              search=optuna_search({"radius_multiplier": (1.5, 4.5)}, {"min_neighbors": (2, 3, 4)}, 6, batch_size=3, seed=7))
    calls = {"n": 0}

    def stop_in_the_second_batch(it, total, desc):
        for res in it:
            yield res
            calls["n"] += 1
            if calls["n"] == 5:  # batch 0 ran 4 units (3 trials + defaults); stop one unit into batch 1
                raise KeyboardInterrupt

    with pytest.raises(RunInterrupted):
        run_sweep(out=tmp_path / "a", executor=SerialExecutor(), progress=stop_in_the_second_batch, **kw)
    spec = json.loads((tmp_path / "a" / "sweep.json").read_text())
    assert spec["status"] == "incomplete" and [b["told"] for b in spec["search"]["batches"]] == [True, False]
    assert main(["sweep", "--resume", str(tmp_path / "a"), "--executor", "serial", "--quiet"]) == 0
    run_sweep(out=tmp_path / "b", executor=SerialExecutor(), **kw)
    sa, sb = (json.loads((tmp_path / x / "sweep.json").read_text()) for x in "ab")
    assert sa["configs"] == sb["configs"] and sa["chosen"] == sb["chosen"] and sa["status"] == "complete"
    cols = ["filter_key", "scan_index", "tp", "fp", "fn", "tn", "status"]
    a, b = (_tune_records(tmp_path / x)[cols].sort_values(cols[:2]).reset_index(drop=True) for x in "ab")
    pd.testing.assert_frame_equal(a, b)
    study = optuna.load_study(study_name="snowbench-sweep", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(tmp_path / "a" / "optuna.journal"))))
    assert sorted(t.number for t in study.trials) == list(range(6))  # nothing asked twice


def test_trials_asked_but_never_stored_are_run_next(tmp_path, split_toy):
    """A crash between ``ask`` and writing sweep.json leaves running trials in the journal: the
    resumed sweep runs them instead of asking new ones."""
    from snowbench import search_optuna as so

    search = optuna_search({"radius_multiplier": (1.5, 4.5)}, {}, 4, batch_size=2, seed=1)
    study = so._open_study(tmp_path, search)
    orphan = study.ask(fixed_distributions=so._distributions(search))
    spec = {"search": search, "configs": [{}], "filter_keys": ["default"], "default_index": 0}
    saved = []
    batch = so._next_batch(spec, study, {"save": saved.append, "filter_key": lambda c: json.dumps(c, sort_keys=True)})
    assert batch["trials"] == [orphan.number] and len(study.trials) == 1
    assert spec["configs"][batch["configs"][0]] == {"radius_multiplier": float(f"{orphan.params['radius_multiplier']:.6g}")}
    assert batch["run"] == [batch["configs"][0], 0] and saved == [spec]


def test_edge_warnings_name_the_parameter_on_the_edge():
    spec = {"filter": "dror", "defaults": {"radius_multiplier": 3.0, "min_neighbors": 3, "k": 1.0},
            "search": {"ranges": {"radius_multiplier": [2.0, 4.0]}, "choices": {"min_neighbors": [2, 3, 4, 5]},
                       "axes": {"k": [1.0, 2.0]}},
            "chosen": {"params": {"radius_multiplier": 3.95, "min_neighbors": 2}}}
    got = edge_warnings(spec)
    assert len(got) == 2
    assert "dror.radius_multiplier=3.95 lies on the upper edge of the searched range [2, 4]" in got[0]
    assert "dror.min_neighbors=2 lies on the lower edge of the searched grid [2, 5]" in got[1]
    spec["chosen"]["params"] = {"radius_multiplier": 3.89, "min_neighbors": 3}  # 0.11 from the end: > 5 % of 2
    assert edge_warnings(spec) == []
    assert edge_warnings({**spec, "chosen": None}) == []


def test_search_options_are_checked(monkeypatch):
    assert search_kind(None, None) == "grid" and search_kind(None, 5) == "random" and search_kind("optuna", 5) == "optuna"
    with pytest.raises(ConfigError, match="--search optuna needs --trials N"):
        search_kind("optuna", None)
    with pytest.raises(ConfigError, match="--search grid takes no --trials N"):
        search_kind("grid", 3)
    with pytest.raises(ConfigError, match="--sampler: unknown sampler 'cma'"):
        optuna_search({"a": (0, 1)}, {}, 3, sampler="cma")
    with pytest.raises(ConfigError, match="needs a search space"):
        optuna_search({}, {}, 3)
    monkeypatch.setitem(sys.modules, "optuna", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'snowbench\[optuna\]'"):
        optuna_search({"a": (0, 1)}, {}, 3)


def test_sweep_without_trials_for_optuna_is_one_line(tmp_path, split_toy, capsys):
    argv = [a for a in _argv(tmp_path / "s") if a not in ("--trials", "6")]
    assert main(argv) == 2
    assert "--search optuna needs --trials N" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["random", "qmc"])
def test_other_samplers_stay_inside_the_space(tmp_path, split_toy, sampler, capsys):
    out = tmp_path / sampler
    argv = _argv(out, "--sampler", sampler)
    argv[argv.index("--trials") + 1] = "3"
    assert main(argv) == 0, capsys.readouterr().err
    spec = json.loads((out / "sweep.json").read_text())
    assert spec["search"]["sampler"] == sampler and len(spec["search"]["batches"]) == 1
    vals = np.array([c["radius_multiplier"] for c in spec["configs"] if c])
    assert len(vals) and np.all((vals >= 1.5) & (vals <= 4.5))


@pytest.mark.slow
def test_optuna_sweep_runs_its_batches_on_dask(tmp_path, wads_root, capsys):
    pytest.importorskip("distributed")
    out = tmp_path / "d"
    assert main(["sweep", "dror", "--dataset", "wads", "--data-root", str(wads_root), "--tune-split", "train",
                 "--eval-split", "val", "--search", "optuna", "--trials", "3", "--batch-size", "2", "--max-scans", "1",
                 "--range", "dror.radius_multiplier=2:4", "--executor", "dask", "--dask-workers", "2", "--out", str(out),
                 "--quiet"]) == 0, capsys.readouterr().err
    spec = json.loads((out / "sweep.json").read_text())
    assert [len(b["trials"]) for b in spec["search"]["batches"]] == [2, 1] and all(b["told"] for b in spec["search"]["batches"])
    rec = _tune_records(out)
    assert sorted(rec["filter_key"]) == sorted(spec["filter_keys"]) and (rec["status"] == "ok").all()
    assert json.loads((out / "tune" / "batch-000" / "manifest.json").read_text())["executor"]["kind"] == "dask"
    assert set(_markers(out / "eval").values()) == {""}


def test_objective_plots_mark_the_defaults_and_the_choice(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.axes import Axes

    from snowbench import sweep as S

    calls = []
    real = Axes.scatter

    def spy(self, x, y, *a, **kw):
        calls.append((None, kw.get("label"), list(np.asarray(x, float)), list(np.asarray(y, float))))
        return real(self, x, y, *a, **kw)

    monkeypatch.setattr(Axes, "scatter", spy)
    df = pd.DataFrame({"config": [0, 1, 2], "radius_multiplier": [3.0, 2.5, 3.5], "objective": [0.5, 0.7, 0.6],
                       "precision": [0.5, 0.6, 0.7], "recall": [0.9, 0.8, 0.7], "eligible": [True] * 3,
                       "is_default": [True, False, False], "pareto": [True] * 3})
    spec = {"filter": "dror", "dataset": {"name": "toy"}, "tune_split": "train", "n_tune_scans": 3,
            "params": ["radius_multiplier"]}
    S._plots(tmp_path, df, spec, Objective("f1"), chosen_index=1)
    marks = {(label, x[0], y[0]) for _, label, x, y in calls if len(x) == 1}
    assert ("defaults", 3.0, 0.5) in marks and ("chosen", 2.5, 0.7) in marks  # (radius_multiplier, objective)
    assert (tmp_path / "plots" / "objective_vs_radius_multiplier.png").is_file()


@pytest.mark.slow
def test_a_batch_run_but_not_marked_told_is_not_told_twice(tmp_path, split_toy, capsys):
    """The process stopped after telling the study but before sweep.json said so: the resume
    reruns nothing, tells nothing twice and ends with the same choice."""
    out = tmp_path / "s"
    argv = _argv(out)
    argv[argv.index("--trials") + 1] = "3"
    assert main(argv) == 0, capsys.readouterr().err
    p = out / "sweep.json"
    before = json.loads(p.read_text())
    spec = dict(json.loads(p.read_text()), status="incomplete", chosen=None)
    spec["search"]["batches"][-1]["told"] = False
    p.write_text(json.dumps(spec))
    parts = sorted((out / "tune" / "batch-000" / "parts").glob("*"))
    journal = (out / "optuna.journal").read_bytes()
    assert main(["sweep", "--resume", str(out), "--executor", "serial", "--quiet"]) == 0, capsys.readouterr().err
    after = json.loads(p.read_text())
    assert after["chosen"] == before["chosen"] and after["search"]["batches"] == before["search"]["batches"]
    assert sorted((out / "tune" / "batch-000" / "parts").glob("*")) == parts
    assert (out / "optuna.journal").read_bytes() == journal  # nothing asked or told
