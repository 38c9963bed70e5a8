"""Registry: decorators, lazy placeholders, a real entry-point plugin, clashes, suggestions."""

import subprocess
import sys
from pathlib import Path

import pytest

import snowbench
from snowbench.base import FilterCard, SnowFilter
from snowbench.registry import DuplicateNameError, Registry, UnknownNameError

PLUGIN_SRC = Path(__file__).parent / "plugin_dist"


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """Install the demo plugin distribution (real dist-info with entry points) into a folder."""
    target = tmp_path_factory.mktemp("site")
    build = tmp_path_factory.mktemp("build")
    import shutil

    shutil.copytree(PLUGIN_SRC, build / "src")
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(target), str(build / "src")], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"could not install the demo plugin: {proc.stderr[-2000:]}")
    assert list(target.glob("snowbench_demo_plugin-0.3.0.dist-info"))
    return target


def test_import_snowbench_is_light():
    code = "import sys, snowbench; snowbench.list_filters(); print('torch' in sys.modules, 'open3d' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"], "import snowbench (and listing) must not import torch or open3d"


def test_decorator_and_placeholder_upgrade():
    reg = Registry("filter", "snowbench.tests.none")
    reg.register("none", "snowbench.filters.baselines:NoneFilter")
    assert not reg.entry("none").loaded
    cls = reg.get("none")
    assert cls is snowbench.get_filter("none") and reg.entry("none").loaded


def test_duplicate_register_names_both_origins():
    reg = Registry("filter", "snowbench.tests.none")

    @reg.register("x")
    class A(SnowFilter):
        card = FilterCard(name="x", title="A")

    with pytest.raises(DuplicateNameError) as exc:
        @reg.register("x")
        class B(SnowFilter):
            card = FilterCard(name="x", title="B")
    assert "test_registry.py" in str(exc.value) and str(exc.value).count("test_registry.py") == 2


def test_unknown_name_suggests():
    with pytest.raises(UnknownNameError, match="Did you mean: dror"):
        snowbench.get_filter("drorr")


def test_create_rejects_unknown_parameter():
    with pytest.raises(TypeError, match="no parameter"):
        snowbench.create_filter("random", snow_prob=0.2)


def test_entry_point_plugin(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_site))
    reg = Registry("filter", "snowbench.filters")
    reg.register("dror", "snowbench.filters.dror:DROR")  # a built-in the plugin clashes with
    names = reg.names()
    assert {"demo_low_intensity", "demo_broken", "dror"} <= set(names)
    listing = {e.name: e for e in reg.list()}
    assert listing["demo_low_intensity"].available
    assert listing["demo_low_intensity"].distribution == "snowbench-demo-plugin==0.3.0"
    assert not listing["demo_broken"].available and "broken on purpose" in listing["demo_broken"].error
    with pytest.raises(ImportError, match="unavailable"):
        reg.get("demo_broken")
    # The clash is reported with both origins and the name cannot be used.
    assert not listing["dror"].available
    with pytest.raises(DuplicateNameError, match=r"snowbench\.filters\.dror:DROR.*snowbench-demo-plugin"):
        reg.get("dror")
    f = reg.create("demo_low_intensity", max_intensity=2.0)
    from snowbench.testing import check_filter

    check_filter(f)
    dreg = Registry("dataset", "snowbench.datasets")
    assert dreg.create("demo_points", n_scans=3).scan_ids() == ["demo/0", "demo/1", "demo/2"]


@pytest.mark.slow
def test_cli_lists_plugin_and_survives_broken_one(plugin_site, tmp_path):
    env = {"PYTHONPATH": str(plugin_site), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", "list", "filters"], capture_output=True,
                          text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = {ln.split()[0]: ln for ln in proc.stdout.splitlines()[1:] if ln.strip()}
    assert "available" in lines["demo_low_intensity"]
    assert "UNAVAILABLE" in lines["demo_broken"]
    assert "UNAVAILABLE" in lines["dror"] and "registered twice" in lines["dror"]
    # A run with the plugin filter works end to end.
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "demo_low_intensity",
                           "--dataset", "demo_points", "--runs-dir", str(tmp_path / "runs"), "--quiet"],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "demo_low_intensity" in proc.stdout and "demo_points: 2 scans" in proc.stdout
    assert "†" not in proc.stdout and "‡" not in proc.stdout


@pytest.mark.slow
def test_plugin_declares_seen_data_through_public_api(plugin_site, tmp_path):
    """A third-party filter's FilterCard.seen_data and seen_data() override mark its rows."""
    import json

    env = {"PYTHONPATH": str(plugin_site), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "demo_tuned,demo_low_intensity",
                           "--dataset", "demo_points", "--dataset-param", "n_scans=3", "--out", str(tmp_path / "run"),
                           "--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = {ln.split()[0]: ln for ln in proc.stdout.splitlines() if ln.startswith("demo_")}
    assert "demo_tuned†" in rows and "demo_low_intensity" in rows
    assert "tuned with labels of 1 evaluated scan(s) (demo/0)" in proc.stdout
    assert "trained on points of 1 evaluated scan(s) (demo/1)" in proc.stdout
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    (dkey,) = man["datasets"]
    tuned = next(v for k, v in man["in_sample"].items() if k.startswith("demo_tuned"))[dkey]
    assert tuned["n_overlap"] == 2 and tuned["marker"] == "†"
    assert tuned["kinds"] == ["tuned with labels", "trained on points"]
    plain = next(v for k, v in man["in_sample"].items() if k.startswith("demo_low"))[dkey]
    assert plain == {"n_overlap": 0, "kinds": [], "marker": "", "detail": ""}


@pytest.mark.slow
def test_plugin_adds_subcommand_and_trainer(plugin_site, tmp_path):
    """A third-party distribution adds a subcommand and a trainer through entry points:
    `snowbench --help` lists the subcommand, both run, a broken one is reported in one line."""
    env = {"PYTHONPATH": str(plugin_site), "PATH": "/usr/bin:/bin", "COLUMNS": "200"}

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "snowbench.cli", *args], capture_output=True, text=True,
                              env=env, cwd=tmp_path)

    helped = cli("--help")
    assert helped.returncode == 0, helped.stderr
    line = [ln for ln in helped.stdout.splitlines() if ln.strip().startswith("demo-stats")][0]
    assert "point counts of the demo dataset" in line and "snowbench-demo-plugin==0.3.0" in line
    assert "demo-broken" in helped.stdout and "UNAVAILABLE" in helped.stdout
    # a plugin command named like a core command is reported, and the core command still runs
    shadow = [ln for ln in helped.stdout.splitlines() if ln.strip().startswith("show ") and "UNAVAILABLE" in ln]
    assert len(shadow) == 1 and "core command 'show'" in shadow[0] and "snowbench-demo-plugin" in shadow[0]
    shown = cli("show", str(tmp_path / "no-such-run"))
    assert shown.returncode == 2 and "demo/0" not in shown.stdout
    proc = cli("demo-stats", "--scans", "3")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["demo/0 100 points", "demo/1 100 points", "demo/2 100 points"]
    proc = cli("demo-broken")
    assert proc.returncode == 2 and "broken on purpose" in proc.stderr and len(proc.stderr.splitlines()) == 1
    # the trainer is listed next to the project's own and trains
    listed = cli("train", "--help")
    assert "demo_low_intensity" in listed.stdout and "lisnownet" in listed.stdout
    proc = cli("train", "demo_low_intensity", "--out", str(tmp_path / "p.json"))
    assert proc.returncode == 0, proc.stderr
    import json

    import numpy as np

    learned = json.loads((tmp_path / "p.json").read_text())["params"]["max_intensity"]
    # independent: the 20 % quantile of the two demo scans' intensities (seeded by scan index)
    rngs = [np.random.default_rng(i) for i in range(2)]
    intensity = np.concatenate([(r.normal(size=(100, 3)), r.integers(0, 5, 100))[1] for r in rngs])
    assert learned == float(np.quantile(intensity, 0.2))


def test_forced_entry_point_rescan_is_not_a_clash(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_site))
    reg = Registry("filter", "snowbench.filters")
    reg.load_entry_points(force=True)
    reg.load_entry_points(force=True)  # the same entry points again (e.g. after installing a plugin)
    assert reg.entry("demo_low_intensity").available and reg.entry("demo_tuned").available


def test_core_cli_names_no_learned_method():
    """The core's commands, trainers and studies of the learned methods come from entry points."""
    import ast

    srcs = [p.read_text() for p in sorted((Path(snowbench.__file__).parent / "cli").glob("*.py"))]
    assert len(srcs) > 1
    strings = [n.value.lower() for src in srcs for n in ast.walk(ast.parse(src))
               if isinstance(n, ast.Constant) and isinstance(n.value, str)]
    for method in ("liornet", "lisnownet", "pseudolabels"):
        assert not [s for s in strings if method in s], method
    from snowbench.registry import commands, studies, trainers

    assert {"liornet", "lisnownet"} <= set(trainers.names()) and "liornet" in studies.names()
    assert "pseudolabels" in commands.names() and commands.is_builtin("pseudolabels")


def test_builtin_table_is_the_one_registration_path():
    """Every built-in is a lazy placeholder of the table whose object carries the same name."""
    from snowbench.registry import _BUILTIN_DATASETS, _BUILTIN_FILTERS, datasets, filters

    for reg, table in ((filters, _BUILTIN_FILTERS), (datasets, _BUILTIN_DATASETS)):
        for name, target in table.items():
            entry = reg.entry(name)
            assert entry.origin == target and reg.is_builtin(name)
            try:
                obj = reg.get(name)
            except ImportError as exc:  # an optional dependency (open3d, torch) is missing
                assert "unavailable" in str(exc)
                continue
            assert obj.card.name == name, (name, obj.card.name)


def test_project_modules_register_only_through_the_table():
    """No project filter or dataset module registers itself (decorator or call): the built-in
    table is the one path for the project's own entries."""
    import ast

    root = Path(__file__).resolve().parents[1]
    used = []
    for folder in ("filters", "datasets", "liornet"):
        for path in (root / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""
                if name in ("register_filter", "register_dataset", "register"):
                    used.append(f"{path.relative_to(root)}:{node.lineno}")
    assert used == []
