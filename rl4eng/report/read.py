"""Reading runs: every ``results.json`` below the paths given, and why a folder was skipped.

A run folder holds a ``results.json`` (finished), a ``failed.json`` (failed) or only ``.hydra/``
(running, killed or timed out); only the finished ones with a usable ``results.json`` are read.
"""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "FAILED",
    "RESULTS",
    "ReportError",
    "RunRecord",
    "Skipped",
    "declaration",
    "expand_paths",
    "find_runs",
    "read_run",
    "report_metrics",
]

RESULTS = "results.json"
FAILED = "failed.json"
#: a ``seeds=[...]`` run's folder holds it: the runs are its ``seed<s>/`` folders, not the folder.
SEEDS = "seeds.json"


class ReportError(ValueError):
    """Nothing to report (no runs, a path that does not exist); the message names the fix."""


@dataclass
class RunRecord:
    """One finished run: its folder, its ``results.json`` and (when present) its ``config.yaml``."""

    path: Path
    results: dict[str, Any]
    config: dict[str, Any] | None = None

    @property
    def env(self) -> str:
        return str(self.results["env"])

    @property
    def algo(self) -> str:
        return str(self.results["algo"])

    @property
    def seed(self) -> Any:
        return self.results.get("seed")

    @property
    def agent(self) -> dict[str, Any]:
        return self.results["policies"][self.algo]

    @property
    def plant(self) -> dict[str, Any]:
        """The plant's declaration this run's ``results.json`` carries (see :func:`declaration`)."""
        return declaration(self.results)


def declaration(results: dict[str, Any]) -> dict[str, Any]:
    """The plant declaration of a ``results.json`` (``Plant.describe()``): title, reference,
    metrics. A file written before results carried it gets the registered plant's (this imports
    the plants, and torch), or a bare one for a plant not registered here."""
    plant = results.get("plant")
    if isinstance(plant, dict) and isinstance(plant.get("metrics"), list):
        return plant
    name = str(results.get("env"))
    try:
        from rl4eng.plants import get_plant

        return get_plant(name).describe()
    except ValueError:
        reference = results.get("reference")
        return {
            "name": name,
            "title": name,
            "reference": reference,
            "reference_text": f"`{reference}`",
            "metrics": [],
            "report_note": None,
            "order": 100,
        }


def report_metrics(plant: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The (key, header, format) of the metrics a plant shows in the report's tables."""
    return [(m["key"], m["header"], m["fmt"]) for m in plant["metrics"] if m.get("report")]


@dataclass
class Skipped:
    """A run folder the report could not use, and why."""

    path: Path
    reason: str


def expand_paths(paths: Sequence[str | Path]) -> list[Path]:
    """The paths given, with globs the shell did not expand (quoted ones) expanded here."""
    out: list[Path] = []
    for text in map(str, paths):
        if Path(text).exists():
            out.append(Path(text))
            continue
        matches = sorted(glob.glob(text)) if any(c in text for c in "*?[") else []
        if not matches:
            raise ReportError(
                f"{text} does not exist: give a multirun folder (outputs/multirun/<date>_<time>), "
                "run folders, or a glob of them"
            )
        out.extend(Path(m) for m in matches)
    return out


def _run_folders(path: Path) -> list[Path]:
    """Run folders at or below ``path``: those with a results.json, a failed.json or a .hydra/,
    and each ``seed<s>/`` of a seeds run (whose own folder, Hydra's job folder, is none)."""
    if path.is_file():
        return [path.parent] if path.name in (RESULTS, FAILED) else []
    found = []
    for root, dirs, files in os.walk(path):
        # .hydra/ and .submitit/ hold Hydra's and submitit's own files, never a run.
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        if SEEDS in files:  # each seed is a run, finished or not
            found.extend(Path(root, d) for d in dirs if d.startswith("seed") and d[4:].isdigit())
        elif RESULTS in files or FAILED in files or os.path.isdir(os.path.join(root, ".hydra")):
            found.append(Path(root))
    return list(dict.fromkeys(found))


def _first_line(text: Any) -> str:
    lines = str(text).strip().splitlines()
    return lines[0] if lines else ""


def _check_results(data: Any) -> str | None:
    """Why ``data`` is not a usable results.json (``None`` when it is)."""
    if not isinstance(data, dict):
        return "not a JSON object"
    for key in ("env", "policies", "reference"):
        if key not in data:
            return f"no '{key}'"
    algo = data.get("algo")
    if algo is None:
        return "no learning agent in it (an `rl4eng.evaluate` run)"
    policies = data["policies"]
    if not isinstance(policies, dict) or algo not in policies:
        return f"no results of its agent '{algo}' under 'policies'"
    lengths = set()
    for name, entry in policies.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("returns"), list):
            return f"no per-episode 'returns' of '{name}'"
        if "return_mean" not in entry:
            return f"no 'return_mean' of '{name}'"
        bad = _not_finite([entry["return_mean"], *entry["returns"]])
        if bad is not None:
            return f"'{name}' has a return of {bad} (every return must be a finite number)"
        lengths.add(len(entry["returns"]))
    if len(lengths) != 1 or 0 in lengths:
        return "the policies' 'returns' lists differ in length (they must share the starts)"
    return None


def _not_finite(values: Sequence[Any]) -> str | None:
    """The first value that is not a finite number, as JSON shows it (``None``: all are)."""
    for value in values:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number or not math.isfinite(value):
            return json.dumps(value)
    return None


def _read_config(folder: Path) -> dict[str, Any] | None:
    path = folder / "config.yaml"
    if not path.is_file():
        return None
    try:
        import yaml

        config = yaml.safe_load(path.read_text())
    except Exception:  # a damaged config only costs the hyperparameter labels
        return None
    return config if isinstance(config, dict) else None


def read_run(folder: Path) -> RunRecord | Skipped:
    """The run in ``folder``, or why it cannot be used."""
    failed = folder / FAILED
    if failed.exists():
        try:
            error = json.loads(failed.read_text()).get("error") or "no error message"
        except (OSError, ValueError, AttributeError):
            error = "failed.json is unreadable"
        return Skipped(folder, f"failed: {_first_line(error)}")
    path = folder / RESULTS
    if not path.exists():
        return Skipped(
            folder, "no results.json: the run did not finish (running, killed, timed out)"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return Skipped(folder, f"unreadable results.json: {_first_line(exc)}")
    problem = _check_results(data)
    if problem is not None:
        return Skipped(folder, f"unusable results.json: {problem}")
    return RunRecord(folder, data, _read_config(folder))


def find_runs(paths: Sequence[str | Path]) -> tuple[list[RunRecord], list[Skipped]]:
    """Every run folder at or below ``paths``: the usable runs and the skipped folders.

    Args:
        paths: multirun folders, run folders, ``results.json`` files or globs of them.

    Returns:
        ``(runs, skipped)``, each sorted by folder.

    Raises:
        ReportError: a path that does not exist (or a glob that matches nothing).
    """
    seen: dict[Path, None] = {}
    for path in expand_paths(paths):
        for folder in _run_folders(path):
            seen.setdefault(folder.resolve(), None)
    runs: list[RunRecord] = []
    skipped: list[Skipped] = []
    for folder in sorted(seen):
        record = read_run(folder)
        (runs if isinstance(record, RunRecord) else skipped).append(record)
    return runs, skipped
