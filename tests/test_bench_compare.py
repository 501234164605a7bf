"""bench/run_all.py --compare: which figures count as regressions (no timing here: the
figures are given)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_all():
    spec = importlib.util.spec_from_file_location("run_all", ROOT / "bench" / "run_all.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_figure_more_than_25_percent_worse_is_a_regression_either_way(run_all, capsys):
    f = run_all.Figures()
    f.add("slow", 12.6, "ms")  # 1.26x the baseline's 10 ms
    f.add("fine", 12.4, "ms")  # 1.24x
    f.add("faster", 5.0, "ms")
    f.add("fewer plans", 79.0, "plans/s", lower_is_better=False)  # 100/79 = 1.27x worse
    f.add("enough plans", 81.0, "plans/s", lower_is_better=False)  # 1.23x
    f.add("new figure", 1.0, "ms")
    base = {
        k: {"value": v}
        for k, v in {
            "slow": 10.0,
            "fine": 10.0,
            "faster": 10.0,
            "fewer plans": 100.0,
            "enough plans": 100.0,
        }.items()
    }
    bad = f.compare(base)
    assert [line.split(":")[0] for line in bad] == ["slow", "fewer plans"]
    out = capsys.readouterr().out
    assert out.count("REGRESSION") == 2 and "| new figure " in out


def test_the_stored_baseline_names_every_figure_with_its_direction(run_all):
    import json

    doc = json.loads(run_all.BASELINE.read_text())
    figures = {k: v for k, v in doc.items() if k not in ("machine", "commit")}
    assert len(figures) >= 15
    for name, fig in figures.items():
        assert fig["value"] > 0 and isinstance(fig["lower_is_better"], bool), name
    assert not figures["throughput 8 clients"]["lower_is_better"]
    assert not figures["simulation real-time factor"]["lower_is_better"]
