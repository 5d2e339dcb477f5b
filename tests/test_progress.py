"""Run progress: a tqdm bar on a terminal, one line per finished run otherwise."""

from __future__ import annotations

import io
import sys

import pytest

from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.results import RunOutcome


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_one_line_per_run_without_a_terminal(capsys: pytest.CaptureFixture[str]) -> None:
    progress = RunProgress(2, 5, label="tip", enabled=True)  # pytest's stderr is no terminal
    progress.put((0, 3, 1.0))
    progress.run_done(RunOutcome(0, error="diverged"))
    progress.run_done(RunOutcome(1, error="diverged"))
    progress.close()
    assert capsys.readouterr().err.splitlines() == ["[tip] run 0 failed (1/2)", "[tip] run 1 failed (2/2)"]


def test_a_tqdm_bar_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    progress = RunProgress(2, 5, label="tip", enabled=True)
    progress.put((0, 3, 90.0))
    progress.put((1, 5, 100.0))
    progress.run_done(RunOutcome(0, error="x"))
    assert progress.bar.n == 10  # the finished run counts all its trials
    progress.close()
    assert "tip" in term.getvalue() and "mean_return=95.00" in term.getvalue()
