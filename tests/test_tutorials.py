"""The documentation's runnable pages: their code blocks run here, in order, exactly as written."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(page: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)


@pytest.mark.slow
def test_bring_your_own_env_tutorial_runs(tmp_path, monkeypatch):
    blocks = python_blocks(ROOT / "docs" / "byo_env.md")
    assert len(blocks) >= 4
    monkeypatch.chdir(tmp_path)  # anything the page writes lands here
    namespace = {"__name__": "byo_env_tutorial"}
    for block in blocks:
        exec(compile(block, "docs/byo_env.md", "exec"), namespace)
    assert namespace["fits"].structure.auroc(namespace["task"].truth()) > 0.9


def test_readme_example_runs(tmp_path, monkeypatch):
    """The README's example, verbatim: the first python block of README.md."""
    (block,) = python_blocks(ROOT / "README.md")[:1]
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "readme_example"}
    exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["result"].structure.probs.shape == (5, 4)
