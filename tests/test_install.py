"""A normal install (``pip install .``, ``pip install git+URL``, a built wheel) runs every command.

The wheel is built once, with pip as a user would, from a copy of the files git sees (tracked, and
untracked ones that are not ignored): what a clone or ``pip install git+URL`` builds from. Building
in the checkout itself would leave a ``build/`` folder whose stale copies end up in later wheels.
``.ci/run`` goes one step further and installs the wheel, with its dependencies, into a fresh
virtual environment.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from conftest import assert_one_line_error
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]


def _source_files(folder: Path) -> list[Path]:
    """Every file under ``folder`` except Python's byte-code caches."""
    return sorted(
        p
        for p in folder.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel ``pip wheel`` builds from the files of this checkout that git sees."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to know which files a clone would hold")
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    source = tmp_path_factory.mktemp("source")
    for name in filter(None, listed.split("\0")):
        if (ROOT / name).is_file():  # a tracked file deleted in the working tree is not
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    # No build isolation: setuptools is already in the environment, and nothing is downloaded.
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation"]
        + ["--wheel-dir", str(out), str(source)],
        check=True,
    )
    wheels = list(out.glob("*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def wheel_names(wheel) -> set[str]:
    with zipfile.ZipFile(wheel) as archive:
        return set(archive.namelist())


@pytest.mark.slow
def test_wheel_holds_every_config(wheel_names):
    configs = [p.relative_to(ROOT / "conf").as_posix() for p in (ROOT / "conf").rglob("*.yaml")]
    assert "config.yaml" in configs and "evaluate.yaml" in configs
    missing = [c for c in configs if f"rl4eng/conf/{c}" not in wheel_names]
    assert not missing, f"conf/ files missing from the wheel as rl4eng/conf/...: {missing}"


@pytest.mark.slow
def test_wheel_holds_every_module_and_data_file(wheel_names):
    package = ROOT / "rl4eng"
    modules = [p for p in _source_files(package) if p.suffix == ".py"]
    data = _source_files(package / "data") if (package / "data").is_dir() else []
    missing = [
        p.relative_to(ROOT).as_posix()
        for p in modules + data
        if p.relative_to(ROOT).as_posix() not in wheel_names
    ]
    # A new subpackage must be added to [tool.setuptools] packages in pyproject.toml.
    assert not missing, f"missing from the wheel (see pyproject.toml): {missing}"


@pytest.mark.slow
def test_wheel_holds_nothing_else(wheel, wheel_names):
    top = {name.split("/", 1)[0] for name in wheel_names}
    assert top == {"rl4eng", "rl4eng-0.1.0.dist-info"}, top
    stray = [
        name
        for name in wheel_names
        if {"tests", "outputs", "__pycache__", "build"} & set(name.split("/"))
        or name.endswith((".pyc", ".pt"))
    ]
    assert not stray, stray
    # The code and configs are about 0.2 MB; the shipped data adds its own size and no more.
    data = ROOT / "rl4eng" / "data"
    data_bytes = sum(p.stat().st_size for p in _source_files(data)) if data.is_dir() else 0
    assert wheel.stat().st_size < 1_000_000 + data_bytes, wheel.stat().st_size


@pytest.mark.slow
def test_installed_wheel_runs_from_any_folder(wheel, tmp_path):
    """Installed from the wheel, a command run elsewhere finds the packaged configs, writes
    ``outputs/`` under the folder it runs from, and takes the user's own config folder."""
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index"]
        + ["--target", str(site), str(wheel)],
        check=True,
    )
    user_conf = tmp_path / "myconf"
    (user_conf / "env").mkdir(parents=True)
    (user_conf / "env" / "mygrid.yaml").write_text(
        "defaults:\n  - gridworld\n  - _self_\nmax_steps: 50\n"
    )
    work = tmp_path / "work"
    work.mkdir()
    # The installed copy comes first on the path (the checkout's editable install, if any, after).
    env = {**os.environ, "PYTHONPATH": str(site)}
    command = ["rl4eng.evaluate", "env=mygrid", "eval.episodes=5", "eval.plots=false"]
    done = subprocess.run(
        [sys.executable, "-m", *command, f"hydra.searchpath=[file://{user_conf}]"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    (run,) = (work / "outputs" / "evaluate" / "mygrid").iterdir()
    assert (run / "results.json").is_file()
    hydra = OmegaConf.load(run / ".hydra" / "hydra.yaml").hydra
    sources = {source.path for source in hydra.runtime.config_sources}
    assert str(site / "rl4eng" / "conf") in sources, sources
    assert str(user_conf) in sources, sources
    env_cfg = OmegaConf.load(run / ".hydra" / "config.yaml").env
    assert env_cfg.name == "gridworld" and env_cfg.max_steps == 50


@pytest.fixture
def no_conf_folder(monkeypatch, tmp_path):
    """rl4eng as if installed in ``tmp_path`` without its configs (the lookup is rl4eng.config's)."""
    from rl4eng import config

    config.conf_dir.cache_clear()
    monkeypatch.setattr(
        config, "__file__", str(tmp_path / "site-packages" / "rl4eng" / "config.py")
    )
    yield tmp_path
    monkeypatch.undo()
    config.conf_dir.cache_clear()


@pytest.mark.slow
def test_missing_configs_are_one_line_naming_the_folders(no_conf_folder, run_main, capsys):
    from rl4eng import cli
    from rl4eng.evaluate import main

    with pytest.raises(FileNotFoundError):
        cli.conf_dir()
    assert run_main(main, "rl4eng.evaluate", ["env=gridworld"]) == 2
    assert_one_line_error(
        capsys.readouterr().err,
        str(no_conf_folder / "site-packages" / "rl4eng" / "conf"),
        str(no_conf_folder / "site-packages" / "conf"),
        "pip install",
    )
