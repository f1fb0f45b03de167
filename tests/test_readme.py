"""Every ```python block of README.md runs as printed.

Each block runs on its own (a fresh namespace, from an empty folder, so whatever it writes goes
there), in this process: torch and the plants are loaded once for all of them. A block that uses
the `sb3` extra is skipped where gymnasium or stable_baselines3 is not installed.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parent.parent / "README.md"


def python_blocks() -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced python block, its indentation (in a list item) removed."""
    text = README.read_text()
    blocks = []
    for match in re.finditer(r"^( *)```python\n(.*?)^\1```", text, re.DOTALL | re.MULTILINE):
        indent, body = match.group(1), match.group(2)
        code = "\n".join(line.removeprefix(indent) for line in body.splitlines())
        blocks.append((text[: match.start()].count("\n") + 1, code))
    return blocks


BLOCKS = python_blocks()


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 3


@pytest.mark.slow
@pytest.mark.parametrize(("line", "code"), BLOCKS, ids=[f"README.md:{n}" for n, _ in BLOCKS])
def test_readme_block_runs_as_printed(line, code, tmp_path, monkeypatch, capsys):
    for extra in ("gymnasium", "stable_baselines3"):
        if re.search(rf"\b{extra}\b", code) and importlib.util.find_spec(extra) is None:
            pytest.skip(f"the block at README.md:{line} needs the sb3 extra ({extra})")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    try:
        exec(compile(code, f"README.md:{line}", "exec"), {"__name__": "__readme__"})
    finally:
        torch.set_num_threads(threads)
    assert capsys.readouterr().out.strip(), "every block prints what it shows"
