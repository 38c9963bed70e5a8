"""Packaging: the wheel builds without setuptools warnings and ships the weights and configs.

Built from this checkout with the environment's setuptools (``--no-build-isolation``, no
network), into a temporary folder.
"""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The wheel is built in place (build/, *.egg-info in the checkout): under pytest-xdist every test
# of this module runs in one worker (make test passes --dist loadgroup), never two builds at once.
pytestmark = pytest.mark.xdist_group("wheel-build-in-checkout")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("setuptools")
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "--no-cache-dir", "-w", str(out)],
        capture_output=True, text=True, cwd=out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheels = list(out.glob("snowbench-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0], proc.stdout + proc.stderr


def test_build_prints_no_setuptools_warnings(wheel):
    _, log = wheel
    lines = [ln for ln in log.splitlines()
             if "warning" in ln.lower() and "Location 'file://" not in ln]  # pip's index notes, not setuptools
    assert not lines, "\n".join(lines[:20])


def test_wheel_ships_weights_and_configs(wheel):
    path, _ = wheel
    names = set(zipfile.ZipFile(path).namelist())
    shipped = {
        "snowbench/filters/weights/lisnownet-synthetic.pt": ROOT / "filters/weights/lisnownet-synthetic.pt",
        "snowbench/filters/weights/lisnownet-wads-mini.pt": ROOT / "filters/weights/lisnownet-wads-mini.pt",
        "liornet/weights/liornet-unetpp-synthetic.pt": ROOT / "liornet/weights/liornet-unetpp-synthetic.pt",
        "liornet/weights/liornet-unet4-distilled.pt": ROOT / "liornet/weights/liornet-unet4-distilled.pt",
    }
    shipped.update({f"snowbench/datasets/configs/{p.name}": p for p in (ROOT / "datasets/configs").glob("*.yaml")})
    assert len(shipped) >= 7
    missing = sorted(k for k in shipped if k not in names)
    assert not missing, missing
    zf = zipfile.ZipFile(path)
    for arc, src in shipped.items():
        assert zf.getinfo(arc).file_size == src.stat().st_size, arc


def test_wheel_ships_every_source_module(wheel):
    """Packages are listed by hand in pyproject.toml; a subpackage left off (e.g. filters/lisnownet/)
    would silently drop out of the wheel."""
    path, _ = wheel
    names = set(zipfile.ZipFile(path).namelist())
    folders = {"filters": "snowbench/filters", "datasets": "snowbench/datasets", "liornet": "liornet",
               "snowbench": "snowbench"}
    expected = {f"{arc}/{p.relative_to(ROOT / folder).as_posix()}"
                for folder, arc in folders.items() for p in (ROOT / folder).rglob("*.py")}
    assert "snowbench/filters/lisnownet/model.py" in expected
    missing = sorted(expected - names)
    assert not missing, missing


def test_installed_package_finds_its_data():
    """Through the installed (editable) package: the built-in label maps and shipped weights load."""
    from importlib import resources
    cfg = resources.files("snowbench.datasets.configs")
    assert {p.name for p in cfg.iterdir() if p.name.endswith(".yaml")} >= {"wads.yaml", "cadc.yaml"}
    w = resources.files("snowbench.filters.weights")
    assert (w / "lisnownet-synthetic.pt").is_file()
    from snowbench.filters.lisnownet import DEFAULT_WEIGHTS
    assert DEFAULT_WEIGHTS.is_file()
    assert (w / DEFAULT_WEIGHTS.name).read_bytes() == DEFAULT_WEIGHTS.read_bytes()
    assert (resources.files("liornet.weights") / "liornet-unetpp-synthetic.pt").is_file()


def _lock() -> dict[str, str]:
    from packaging.utils import canonicalize_name

    pins = {}
    for line in (ROOT / "requirements" / "lock.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            name, _, version = line.partition("==")
            assert version, f"lock line without an exact pin: {line!r}"
            pins[canonicalize_name(name.split("[")[0])] = version.split(";")[0].strip()
    return pins


def test_every_dependency_of_the_setup_is_pinned_in_the_lock_within_its_range():
    import tomllib
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    wanted = list(project["dependencies"])
    for extra in ("torch", "open3d", "dask", "optuna", "onnx", "openvino", "dev"):  # what `make setup` installs (EXTRAS in the Makefile)
        wanted += extras[extra]
    assert "EXTRAS := torch,open3d,dask,optuna,onnx,openvino,dev" in (ROOT / "Makefile").read_text()
    pins = _lock()
    for spec in wanted:
        req = Requirement(spec)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in requirements/lock.txt: run make lock"
        assert req.specifier.contains(Version(pins[name]), prereleases=True), \
            f"{req.name}=={pins[name]} in the lock is outside pyproject's range {req.specifier}: run make lock"


@pytest.mark.skipif(bool(__import__("os").environ.get("SNOWBENCH_UNLOCKED")),
                    reason="make test-latest runs the newest versions on purpose (SNOWBENCH_UNLOCKED=1)")
def test_the_environment_is_the_locked_one():
    import sysconfig
    from importlib import metadata

    from packaging.utils import canonicalize_name

    # Only the environment's own site-packages: setuptools puts its vendored copies on sys.path.
    site = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    installed = {canonicalize_name(d.metadata["Name"]): d.version for d in metadata.distributions(path=site)}
    wrong = {n: (v, installed.get(n)) for n, v in _lock().items() if installed.get(n) != v}
    assert not wrong, f"installed versions differ from requirements/lock.txt (run make setup): {wrong}"
