"""The benchmarks write their tables and figures into the docs, between markers, and nowhere else.

Every test here writes into a copy of the pages under ``tmp_path``: a test never touches the
repository's own docs/ or README.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pytest
from conftest import assert_one_line_error
from test_report import D_OPTIMAL, D_PID, DQN, OPTIMAL, PID, PID_TUNED, PPO, write_run

from rl4eng import report as rep
from rl4eng.bench import docs
from rl4eng.bench import quality as bench

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = docs.marker("quality", None, False), docs.marker("quality", None, True)


@pytest.fixture
def out_dir(tmp_path: Path) -> Path:
    """A finished benchmark's folder: 4 ppo seeds (continuous tank), 2 dqn (discrete), its report."""
    root = tmp_path / "bench"
    for seed, returns in PPO.items():
        write_run(
            root / f"{seed}_tank_ppo_seed{seed}",
            env="tank",
            algo="ppo",
            seed=seed,
            agent=returns,
            baselines={"pid": PID, "pid_tuned": PID_TUNED},
            optimal=OPTIMAL,
            reference="pid",
            env_params={"action_mode": "continuous"},
            history=[{"frames": 0, "eval_return": -20.0}, {"frames": 1000, "eval_return": -11.0}],
        )
    for seed, returns in DQN.items():
        write_run(
            root / f"{4 + seed}_tank_dqn_seed{seed}",
            env="tank",
            algo="dqn",
            seed=seed,
            agent=returns,
            baselines={"pid": D_PID},
            optimal=D_OPTIMAL,
            reference="pid",
            env_params={"action_mode": "discrete"},
        )
    (root / "multirun.yaml").write_text("hydra: {}\n")
    rep.write_report(rep.load_report([root]), root, plots=False)  # report.md, as the bench does
    return root


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """A copy of the project's pages that the benchmark writes into, and its README."""
    proj = tmp_path / "project"
    (proj / "docs" / "results").mkdir(parents=True)
    shutil.copy(ROOT / "docs" / "results" / "quality.md", proj / "docs" / "results")
    shutil.copy(ROOT / "README.md", proj)
    return proj


def _outside(text: str, begin: str = BEGIN, end: str = END) -> tuple[str, str]:
    return text[: text.index(begin)], text[text.index(end) :]


def test_replace_block_changes_only_the_marked_part():
    page = f"# Title\n\nby hand\n\n{BEGIN}\nold numbers\n{END}\n\nmore by hand\n"
    new = docs.replace_block(page, "quality", "| new | table |")
    assert new == f"# Title\n\nby hand\n\n{BEGIN}\n| new | table |\n{END}\n\nmore by hand\n"
    assert docs.replace_block(new, "quality", "| new | table |") == new  # idempotent
    with pytest.raises(docs.DocsError, match="no single"):
        docs.replace_block("# no markers\n", "quality", "x")
    with pytest.raises(docs.DocsError, match="no single"):
        docs.replace_block(f"{END}\n{BEGIN}\n", "quality", "x")  # out of order


@pytest.mark.slow
def test_from_renders_the_tables_targets_and_figures(out_dir, project, capsys):
    rep.write_report(rep.load_report([out_dir]), out_dir)  # the bench's report with its figures
    page = project / "docs" / "results" / "quality.md"
    readme = project / "README.md"
    before, before_readme = page.read_text(), readme.read_text()
    argv = ["--from", str(out_dir), "--docs", str(project / "docs")]
    assert bench.main(argv) == 0
    assert "docs: wrote" in capsys.readouterr().out
    text = page.read_text()
    # what the benchmark measured, between the markers; the hand-written text around them as it was
    assert _outside(text) == _outside(before)
    block = text[text.index(BEGIN) : text.index(END)]
    report = rep.load_report([out_dir])
    for group in report.groups:
        assert f"### {group.label}" in block
        assert rep.group_table(group).strip() in block
    assert "| env | algo | actions | target |" in block
    assert "Provenance" in block and "python -m rl4eng.bench quality --from OUT_DIR" in block
    for name in ("learning_curves.png", "gap_bars.png"):
        assert f"](../img/{name})" in block
        assert (project / "docs" / "img" / name).read_bytes() == (out_dir / name).read_bytes()
    # the README's headline: one row per agent, against its plant's best baseline
    headline = docs.marker("quality", "headline", False), docs.marker("quality", "headline", True)
    new_readme = readme.read_text()
    assert _outside(new_readme, *headline) == _outside(before_readme, *headline)
    table = new_readme[new_readme.index(headline[0]) : new_readme.index(headline[1])]
    ppo = next(r for r in report.groups[0].rows if r.policy == "ppo")
    assert f"| `ppo` | {ppo.score:.3f} [{ppo.score_ci[0]:.3f}, {ppo.score_ci[1]:.3f}] |" in table
    assert "`pid_tuned`" in table and "](docs/results/quality.md)" in table
    # rendering again from the same output changes nothing
    assert bench.main(argv) == 0
    assert page.read_text() == text and readme.read_text() == new_readme


def test_a_page_without_markers_is_refused_before_any_work(out_dir, project, capsys):
    page = project / "docs" / "results" / "quality.md"
    page.write_text("# written by hand, no markers\n")
    readme = (project / "README.md").read_text()
    assert bench.main(["--from", str(out_dir), "--docs", str(project / "docs")]) == 2
    assert_one_line_error(capsys.readouterr().err, "--no-docs")
    assert page.read_text() == "# written by hand, no markers\n"
    assert (project / "README.md").read_text() == readme
    assert not (project / "docs" / "img").exists()
    # ... and so is a docs folder without the page, before a sweep would start
    assert bench.main(["--docs", str(project / "elsewhere"), "--out", str(out_dir / "x")]) == 2
    assert_one_line_error(capsys.readouterr().err, "does not exist")
    assert not (out_dir / "x").exists()


def test_from_a_folder_without_runs_is_a_one_line_error(tmp_path, project, capsys):
    assert bench.main(["--from", str(tmp_path / "none"), "--docs", str(project / "docs")]) == 2
    assert_one_line_error(capsys.readouterr().err, "--from names the --out folder")


def test_which_docs_a_benchmark_writes(tmp_path, monkeypatch):
    def args(*argv: str) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        docs.add_arguments(parser, "quality", bench.PAGE)
        return parser.parse_args(list(argv))

    monkeypatch.chdir(tmp_path)
    assert docs.docs_dir(args(), bench.PAGE) is None  # no docs/ here: nothing written
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / bench.PAGE).write_text(f"{BEGIN}\n{END}\n")
    assert docs.docs_dir(args(), bench.PAGE) == Path("docs")  # a checkout: its docs/
    assert docs.docs_dir(args("--no-docs"), bench.PAGE) is None
    assert docs.docs_dir(args(), bench.PAGE, smoke=True) is None  # --tiny never writes by default
    assert docs.docs_dir(args("--docs", "d"), bench.PAGE, smoke=True) == Path("d")
    assert docs.docs_dir(args("--docs", "d", "--no-docs"), bench.PAGE) is None


def test_side_by_side_sets_each_agents_score_and_interval_beside_the_other_benchs():
    from rl4eng.bench.quality import side_by_side
    from rl4eng.report.stats import GroupReport, Report, Row

    def report(score, ci):
        agent = Row("ppo", "agent", 5, score, ci, score, -7.6, {}, algo="ppo")
        group = GroupReport("tank", "tank", {}, None, "pid", 200, 1000, [agent], [], {}, {}, 50)
        return [(None, Report([group], [], [], []))]

    text = side_by_side(report(0.997, (0.996, 0.998)), report(0.999, (0.998, 0.999)))
    assert (
        "| tank | `ppo` | 5 | 0.997 [0.996, 0.998] | 5 | 0.999 [0.998, 0.999] | -0.002 | yes |"
        in text
    )
    assert "1 of 1 agents' intervals overlap" in text
    apart = side_by_side(report(0.90, (0.89, 0.91)), report(0.99, (0.98, 0.995)))
    assert "| **no** |" in apart and "0 of 1" in apart
