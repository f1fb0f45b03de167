"""The README and the manual in docs/ show what the code does.

Every ```python block of README.md and of the pages under docs/ runs as printed. Each block runs on
its own (a fresh namespace, from an empty folder, so whatever it writes goes there), in this
process: torch and the plants are loaded once for all of them. A block that uses the `sb3` extra is
skipped where gymnasium or stable_baselines3 is not installed. Where the text right after a block
says what it prints (``It prints `...` ``), the output must hold it.

The rest checks what the README promises a newcomer: its two Quick start commands are the ones
`.ci/run` runs, its links lead to files that exist, it stays short, and neither it nor a page of
docs/ narrates the history of its own making.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]


def python_blocks(path: Path) -> list[tuple[int, str, str]]:
    """``(line, code, text after)`` of every fenced python block, its indentation removed."""
    text = path.read_text()
    blocks = []
    for match in re.finditer(r"^( *)```python\n(.*?)^\1```\n", text, re.DOTALL | re.MULTILINE):
        indent, body = match.group(1), match.group(2)
        code = "\n".join(line.removeprefix(indent) for line in body.splitlines())
        after = text[match.end() :].lstrip("\n").split("\n\n", 1)[0]
        blocks.append((text[: match.start()].count("\n") + 1, code, after))
    return blocks


BLOCKS = [
    (f"{page.relative_to(ROOT)}:{line}", code, after)
    for page in PAGES
    for line, code, after in python_blocks(page)
]


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 3
    assert python_blocks(README), "the README shows at least one example that runs"


@pytest.mark.slow
@pytest.mark.parametrize(("where", "code", "after"), BLOCKS, ids=[w for w, _, _ in BLOCKS])
def test_readme_block_runs_as_printed(where, code, after, tmp_path, monkeypatch, capsys):
    for extra in ("gymnasium", "stable_baselines3"):
        if re.search(rf"\b{extra}\b", code) and importlib.util.find_spec(extra) is None:
            pytest.skip(f"the block at {where} needs the sb3 extra ({extra})")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    try:
        exec(compile(code, where, "exec"), {"__name__": "__readme__"})
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert out.strip(), "every block prints what it shows"
    said = re.match(r"It prints `([^`]+)`", after)
    if said:
        assert said.group(1) in out, f"{where} says it prints {said.group(1)!r}"


def _quick_start() -> list[str]:
    text = README.read_text()
    section = text[text.index("## Quick start") :]
    return re.findall(r"^```bash\n(python3 -m venv .+)\n```", section, re.MULTILINE)[:2]


def test_the_quick_start_is_two_commands_that_ci_runs():
    commands = _quick_start()
    assert len(commands) == 2
    first, second = commands
    assert first.endswith("pip install -e . && python -m rl4eng.train")
    assert second.endswith("&& pytest")
    # .ci/run installs what the second command installs, torch first, then runs pytest.
    ci = (ROOT / ".ci" / "run").read_text()
    for step in re.findall(r"pip install (torch==[\d.]+|-e '[^']+')", second):
        assert f"pip install -q {step}" in ci, f".ci/run does not run `pip install {step}`"
    assert ci.rstrip().endswith("pytest")


def test_the_readme_is_short_and_its_links_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= 300, "the README is an entry point: the manual is docs/"
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [link for link in links if not re.match(r"[a-z]+://", link)]
    assert local, "the README links to its manual"
    missing = [link for link in local if not (ROOT / link).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


#: how a lab notebook speaks; a manual says what the code does now.
NOTEBOOK = re.compile(
    r"\b(this|last|previous|earlier|next|second|third|fourth|fifth) round\b|\bround ?\d\b"
    r"|earlier sweep|last time",
    re.IGNORECASE,
)


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_no_page_narrates_its_own_history(page):
    hits = [
        f"{page.relative_to(ROOT)}:{n}: {line.strip()}"
        for n, line in enumerate(page.read_text().splitlines(), 1)
        if NOTEBOOK.search(line)
    ]
    assert not hits, "\n".join(hits)


def test_no_comment_or_config_header_narrates_history():
    """Comments and yaml headers say why the code is as it is; its history is in docs/experiments/."""
    files = sorted((ROOT / "rl4eng").rglob("*.py")) + sorted((ROOT / "conf").rglob("*.yaml"))
    hits = [
        f"{f.relative_to(ROOT)}:{n}: {line.strip()}"
        for f in files
        for n, line in enumerate(f.read_text().splitlines(), 1)
        if NOTEBOOK.search(line)
    ]
    assert not hits, "\n".join(hits)


def test_the_generated_parts_have_their_markers():
    """`python -m rl4eng.bench quality|conditions|speed|plants` write between these markers."""
    from rl4eng.bench.docs import marker

    for page, bench, part in (
        ("docs/results/quality.md", "quality", None),
        ("README.md", "quality", "headline"),
        ("docs/results/conditions.md", "conditions", None),
        ("docs/results/speed.md", "speed", None),
        ("docs/guide/your-plant.md", "plants", None),
    ):
        text = (ROOT / page).read_text()
        for end in (False, True):
            assert text.count(marker(bench, part, end)) == 1, (page, marker(bench, part, end))
