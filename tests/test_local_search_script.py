"""experiments/local_search.py: it rebuilds each run's final policy exactly and searches around it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def test_the_final_policy_is_rebuilt_and_the_search_never_reports_worse(
    quick_tip: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    pytest.importorskip("cma")
    capsys.readouterr()
    argv = [str(quick_tip), "--runs", "all", "--evals", "6", "--workers", "1"]
    assert experiment_script("local_search").main(argv) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("run_")]
    assert len(lines) == 3
    for line in lines:
        with np.load(quick_tip / "runs" / line[:7] / "result.npz") as r:
            final, via = float(r["final_return"]), 1e3 * r["final_via_m"]
        assert f"final return {final:.2f}, via {np.round(via, 1).tolist()} mm" in line  # the experiment's own figures
        best = float(line.split("best nearby ")[1].split(",")[0])
        assert best >= round(final, 2)
    assert "return gain median" in out


def test_bad_input_is_refused(quick_tip: Path, tmp_path: Path, experiment_script) -> None:
    pytest.importorskip("cma")
    q = str(quick_tip)
    for argv in ([str(tmp_path)], [q, "--runs", "7"], [q, "--runs", "x"], [q, "--evals", "0"], [q, "--seed", "-1"]):
        with pytest.raises(SystemExit) as err:
            experiment_script("local_search").main(argv)
        assert err.value.code == 2


def test_entered_rate_is_the_success_rate_the_floor_rule_sees(experiment_script) -> None:
    """Oracle: the optimizer's own floor scales, unclipped, go up exactly on the trials that entered."""
    from stiffflop_mj.learning.rwem import RewardWeightedEM

    rng = np.random.default_rng(4)
    es = RewardWeightedEM(np.zeros(4), np.eye(4), n_best=3, n_initial=5, groups=[0, 0, 1, 1], rng=1,
                          floor_rule="success", floor_scale_min=1e-12, floor_scale_max=1e12)  # fmt: skip
    ups = []
    for _ in range(60):
        before = es.floor_scales
        c = rng.uniform(0.0, 1.0, size=2) ** 3
        es.tell(es.ask(), float(c.sum()), c)
        ups.append(es.floor_scales > before)
    ups = np.array(ups[5:])  # the first n_initial trials do not adapt the floor
    rate = experiment_script("local_search").entered_rate(es.credits, es.n_best, es.n_initial, last=40)
    assert rate == pytest.approx(ups[-40:].mean())
    assert 0.0 < rate < 0.5
