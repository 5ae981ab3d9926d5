"""The README's Python examples run as written (examples are tests)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_python_examples():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the examples write their files here
    namespace: dict = {"__name__": "__readme__"}
    exec(compile(BLOCKS[index], f"README.md block {index + 1}", "exec"), namespace)  # noqa: S102
    assert capsys.readouterr().out  # every example prints its result
    if "report" in namespace and "solution" in namespace:
        # The report counts the refinement's y-configurations without being told.
        assert namespace["report"].as_dict()["y"] == namespace["solution"].n_y > 0
