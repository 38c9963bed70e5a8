"""snowbench describe: parameters from the constructor and the numpydoc docstring, and the card."""

import inspect

import pytest

from snowbench.cli import main
from snowbench.describe import describe, parse_parameters
from snowbench.registry import datasets, filters

DOC = """Something.

    Parameters
    ----------
    radius_m : float
        R, metres, the search radius (default 0.1). Second sentence.
    a, b : int
        Shared text
        over two lines.
    flag : bool

    Returns
    -------
    mask : ndarray
        Not a parameter.
"""


def test_parse_parameters_reads_numpydoc_entries_and_stops_at_next_section():
    got = parse_parameters(DOC)
    assert list(got) == ["radius_m", "a", "b", "flag"]
    assert got["radius_m"] == {"type": "float", "text": "R, metres, the search radius (default 0.1). Second sentence."}
    assert got["a"]["text"] == got["b"]["text"] == "Shared text over two lines."
    assert got["flag"] == {"type": "bool", "text": ""}
    assert parse_parameters("no sections here") == {}


def test_describe_dror_lists_every_parameter_default_unit_and_card(capsys):
    assert main(["describe", "dror"]) == 0
    out = capsys.readouterr().out
    cls = filters.get("dror")
    rows = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("  ") and ln.split()
            and ln.split()[0] in cls._param_names()}
    assert set(rows) == set(cls._param_names())
    for name, p in inspect.signature(cls.__init__).parameters.items():
        if name != "self":
            assert repr(p.default) in rows[name]
    assert " m " in rows["min_search_radius_m"] and " deg " in rows["azimuth_resolution_deg"]
    assert "unitless" in rows["radius_multiplier"]
    assert cls.card.citation in out and "training data" in out


@pytest.mark.parametrize("name", [e.name for e in filters.list() if e.available and filters.is_builtin(e.name)])
def test_every_builtin_filter_parameter_is_documented(name):
    text = describe(name)
    assert "(undocumented)" not in text, text


def test_describe_dataset_and_learned_filter_seen_data():
    text = describe("wads")
    assert text.startswith("dataset wads:") and "root" in text and datasets.get("wads").card.citation in text
    lf = [e.name for e in filters.list() if e.available and filters.get(e.name).card.seen_data]
    if lf:
        assert "seen data" in describe(lf[0]) and filters.get(lf[0]).card.seen_data[0].dataset in describe(lf[0])


def test_describe_unknown_name_is_one_line_error(capsys):
    assert main(["describe", "drorr"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown filter 'drorr'" in err[0] and "dror" in err[0]
