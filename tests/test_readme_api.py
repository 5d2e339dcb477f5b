"""The README's Python snippets run as printed, and say what they print."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippets() -> list[str]:
    section = README.read_text().split("## Python API", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_the_readme_has_three_api_snippets() -> None:
    assert len(_snippets()) == 3


@pytest.mark.parametrize("index", range(3))
def test_snippet_runs(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    namespace: dict[str, object] = {}
    exec(compile(_snippets()[index], f"README snippet {index + 1}", "exec"), namespace)  # noqa: S102
    if index == 0:
        np.testing.assert_allclose(namespace["tip"], [0.03, 0.02, 0.13], atol=1e-6)
        assert namespace["body"].shape == (61, 3)  # type: ignore[attr-defined]
    if index == 1:
        out = capsys.readouterr().out
        assert out.startswith("True"), out
        measured = np.array(re.findall(r"[-\d.]+(?:e-?\d+)?", out.split("[", 1)[1]), dtype=float)
        np.testing.assert_allclose(measured, np.tile([0.6, 0.2, 0.2], 3), atol=0.01)
    if index == 2:
        assert float(capsys.readouterr().out) >= 0.0
