"""What a plant declares: everything the generic code needs to train on it, judge it and show it.

A :class:`Plant` is a small class next to its env (``rl4eng/plants/<name>/__init__.py``). The
evaluation harness, the report, the figures, the Gymnasium wrapper and the benchmarks read these
declarations; none of them tests a plant's name or type. Adding a plant is one env class, one
declaration and one call to :func:`rl4eng.plants.register_plant` (see docs/guide/extending.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    import numpy as np
    import torch
    from tensordict import TensorDictBase

    from rl4eng.plants.env import EngineeringEnv
    from rl4eng.policy import FixedPolicy

__all__ = ["Metric", "Plant", "QualityTarget"]


@dataclasses.dataclass(frozen=True)
class Metric:
    """An engineering metric of one episode, as the tables show it.

    Attributes:
        key: the key in ``env.episode_metrics`` (or one :meth:`Plant.derive_metrics` adds).
        header: the column header, with the unit (``"MSE (m²)"``).
        fmt: how a value is printed (``"{:.4f}"``, ``"{:.1%}"``).
        report: also a column of the report across seeds (which keeps its tables narrow).
    """

    key: str
    header: str
    fmt: str = "{:.3f}"
    report: bool = False


@dataclasses.dataclass(frozen=True)
class QualityTarget:
    """What an algorithm's default settings must reach on this plant (``rl4eng.bench``).

    Attributes:
        algo: the algorithm (a key of ``rl4eng.agents.AGENTS``).
        metric: ``"score"`` or a metric key of the plant.
        threshold: the mean over seeds must be at least this.
        action_mode: the env's ``action_mode`` the target is for (``None``: the plant has one).
        overrides: settings beside the defaults (Hydra overrides, e.g. a variant of
            ``conf/env_algo/``); a target with them is run in a sweep of its own.
    """

    algo: str
    metric: str
    threshold: float
    action_mode: str | None = None
    overrides: tuple[str, ...] = ()


class Plant:
    """The declaration of one plant. Subclass it, set the class attributes, override the hooks.

    Class attributes:
        name: the registry name (``env=<name>`` on the command line).
        env_cls: the batched TorchRL env (an :class:`~rl4eng.plants.env.EngineeringEnv`).
        title: how tables and figures name the plant (``"grid world"``).
        reference: the baseline that scores 0: ``score = (R - R_ref) / (R_opt - R_ref)``.
        reference_text: how the report names it (``"PID (`pid`)"``).
        metrics: the engineering metrics of the tables, in order.
        tuned_baselines: the baselines tuned on the plant. Judged on a changed plant, each also
            appears frozen (``<name>_frozen``, tuned for the training plant), beside the re-tuned.
        gym_id: its Gymnasium id (``None``: none).
        quality_targets: what the shipped defaults must reach (``python -m rl4eng.bench quality``).
        report_note: a line the report adds under its header when this plant is in it.
        order: where its tables come in a report (lower first).
        command_budget_s: the most seconds one default ``python -m rl4eng.train env=<name>
            algo=A`` may take, whole command, on the project's 2-core CPU machine (the speed
            bench's target; the chapter's plants 20 s, the larger ones their issues' 60 s).
        finite_horizon: the objective ends at the episode's last step (``True`` for a declared
            plant): the default agents' value targets end there (``algo.horizon_terminal``).
        keep_best: the default agents are judged on the policy of their best periodic
            evaluation on the validation starts, not their last (``True`` for a declared plant,
            whose learning curves the defaults were not tuned on: ``algo.keep_best``).
        data_params: env parameters that pin the data the env read from outside its config
            (a file's content hash): the env fills them in ``env.params``, a training run
            records them with its config (so a resume refuses other data), and
            ``evaluate checkpoint=`` reads the data as it is now and names a change in
            ``env_changed``.
        config_dir: a folder of the plant's own Hydra configs, laid out like ``conf/`` (e.g.
            ``env_algo/<name>_ppo.yaml``, its tuned settings for PPO); every command adds it to
            Hydra's search path, so no ``hydra.searchpath=`` is needed (``None``: none).
    """

    name: ClassVar[str] = ""
    env_cls: ClassVar[type[EngineeringEnv]]
    title: ClassVar[str] = ""
    reference: ClassVar[str] = ""
    reference_text: ClassVar[str] = ""
    metrics: ClassVar[tuple[Metric, ...]] = ()
    tuned_baselines: ClassVar[tuple[str, ...]] = ()
    gym_id: ClassVar[str | None] = None
    quality_targets: ClassVar[tuple[QualityTarget, ...]] = ()
    report_note: ClassVar[str | None] = None
    order: ClassVar[int] = 100
    command_budget_s: ClassVar[float] = 20.0
    #: ``False``: the plant would go on past its time limit, and the last step's value is
    #: bootstrapped (the shipped plants, whose results stay as they were).
    finite_horizon: ClassVar[bool] = False
    #: ``False``: the last policy is judged (the shipped plants, whose results stay as they were).
    keep_best: ClassVar[bool] = False
    data_params: ClassVar[tuple[str, ...]] = ()
    config_dir: ClassVar[Path | str | None] = None

    # ------------------------------------------------------------------ baselines and optimum
    def baseline_factories(
        self,
        env: EngineeringEnv,
        *,
        tune_seed: int,
        tuned_on: EngineeringEnv | None = None,
    ) -> dict[str, Callable[[], FixedPolicy]]:
        """Every baseline of the plant, by name, as a function that builds it (tuning included).

        The one place a plant names its baselines: :meth:`baselines` builds them and
        :meth:`baseline_names` lists them without building any (the tests and the figures read
        the names). Arguments as :meth:`baselines`.
        """
        raise NotImplementedError

    def baselines(
        self,
        env: EngineeringEnv,
        *,
        tune_seed: int,
        tuned_on: EngineeringEnv | None = None,
    ) -> dict[str, FixedPolicy]:
        """Every baseline of the plant, by name, for ``env`` (built from
        :meth:`baseline_factories`; a plant may override this instead).

        Args:
            env: the plant the baselines will run on (any batch size).
            tune_seed: seed of the training starts the tuned baselines are tuned on (never the
                evaluation starts).
            tuned_on: tune on this plant instead of ``env`` (the training plant, for the frozen
                baselines of a changed plant).
        """
        factories = self.baseline_factories(env, tune_seed=tune_seed, tuned_on=tuned_on)
        return {name: build() for name, build in factories.items()}

    def baseline_names(self, env: EngineeringEnv, *, frozen: bool = False) -> tuple[str, ...]:
        """The names :meth:`baselines` gives for ``env``, in order, none of them built.

        Args:
            env: the plant (its options may add or remove baselines).
            frozen: also the ``<name>_frozen`` copies of the tuned baselines that a changed
                plant's table shows.
        """
        if type(self).baseline_factories is Plant.baseline_factories:
            names = tuple(self.baselines(env, tune_seed=0))  # overrides baselines: build them
        else:
            names = tuple(self.baseline_factories(env, tune_seed=0))
        if frozen:
            names += tuple(f"{n}_frozen" for n in self.tuned_baselines)
        return names

    def optimum(self, env: EngineeringEnv) -> FixedPolicy:
        """The optimal policy of ``env`` (a FixedPolicy, with ``optimal_return(tensordict)``)."""
        raise NotImplementedError

    def calibration_policy(self, env: EngineeringEnv) -> FixedPolicy | None:
        """The controller whose returns set the default agents' reward scale on ``env``.

        :func:`rl4eng.agents.normalize.calibrate` scales the rewards the agents learn by
        ``1 / rms`` of this policy's discounted return-to-go, so that the values a critic fits
        are of order one where a controller works (a declared plant: its ``pid``). ``None``
        (the default): uniformly random actions. The shipped plants fix their scales in
        ``conf/env_algo``, so this reaches plants without such a file.
        """
        return None

    def optimum_is_exact(self, env: EngineeringEnv) -> bool:
        """True when :meth:`optimum` is the optimum of ``env`` itself (an upper bound)."""
        return True

    def optimum_note(self, env: EngineeringEnv) -> str | None:
        """What ``optimal`` is when it is not exact, said beside every score (``None``: exact)."""
        return None

    def optimum_label(self, env: EngineeringEnv) -> str:
        """How tables name ``optimal`` (e.g. ``"optimal (oracle: reads the true level)"``)."""
        return "optimal"

    def eval_params(self, params: dict[str, Any], stage: str) -> dict[str, Any]:
        """The env parameters an agent trained on ``params`` is judged on.

        Args:
            params: the training env's parameters (with ``name``).
            stage: ``"periodic"`` (the evaluations during training, where settings may be
                compared) or ``"final"`` (the table a run ends with).

        Returns:
            The parameters of the plant judged (default: the training plant itself). A plant
            with data splits returns its validation split for ``"periodic"`` and its test split
            for ``"final"``, so that nothing is chosen on the test draws.
        """
        return dict(params)

    # ------------------------------------------------------------------ metrics
    def derive_metrics(self, summary: dict[str, dict[str, Any]]) -> None:
        """Add metrics that compare policies (the battery's savings vs ``hold``) to a summary.

        ``summary`` maps a policy name to its entry, whose ``"metrics"`` dict this may extend.
        """

    # ------------------------------------------------------------------ what the user sees
    def plot_trajectories(
        self,
        env: EngineeringEnv,
        trajectories: Mapping[str, TensorDictBase],
        alive: Mapping[str, torch.Tensor],
        out_dir: Path,
        *,
        policies: Mapping[str, Any],
    ) -> list[Path]:
        """Write the plant's trajectory figure(s) into ``out_dir``; return their paths."""
        return []

    def plot_policy_view(
        self, env: EngineeringEnv, policies: Mapping[str, Any], out_dir: Path
    ) -> list[Path]:
        """Write what each policy does over the plant's states, beside the optimum's.

        ``python -m rl4eng.evaluate checkpoint=RUN eval.policy_view=true`` (and a training run
        with ``eval.policy_view=true``) calls this with the agent and ``"optimal"``.

        Args:
            env: the plant the policies act on (batch size 1; copies of it are placed in states).
            policies: name -> policy (memoryless ones: the agents and the optimum).
            out_dir: the run folder.

        Returns:
            The paths written (default: none, the plant has no policy view).
        """
        return []

    def plot_conditions(
        self,
        envs: Mapping[str, EngineeringEnv],
        trajectories: Mapping[str, Mapping[str, TensorDictBase]],
        alive: Mapping[str, Mapping[str, torch.Tensor]],
        path: Path,
        *,
        lead: str,
    ) -> list[Path]:
        """Draw a few conditions side by side (condition -> policy -> trajectory) into ``path``.

        ``lead``: the policy the figure is about (the agent). Returns the paths written.
        """
        return []

    def observation_bounds(self, env: EngineeringEnv) -> tuple[np.ndarray, np.ndarray] | None:
        """Finite bounds of the ``observation`` vector for Gymnasium (``None``: unbounded)."""
        return None

    # ------------------------------------------------------------------ changed plants
    def variant_error(
        self,
        trained: EngineeringEnv,
        judged: EngineeringEnv,
        *,
        reads: tuple[str, ...] = ("observation", "state"),
    ) -> str | None:
        """Why an agent trained on ``trained`` cannot act on ``judged`` (``None``: it can).

        The default compares what the agent reads (``reads``: its policy's input keys, of
        ``observation`` and ``state``) and writes (the action spec).
        """
        for key in ("observation", "state"):
            if key not in reads:
                continue
            a, b = trained.observation_spec.get(key, None), judged.observation_spec.get(key, None)
            if (a is None) != (b is None) or (a is not None and a.shape[-1:] != b.shape[-1:]):
                return f"its {key!r} has another shape"
            if key == "state" and a is not None and trained.n_states != judged.n_states:
                return f"its tabular state has {judged.n_states} values, not {trained.n_states}"
        if trained.discrete_actions != judged.discrete_actions:
            return "its actions are of another kind (discrete vs continuous)"
        if trained.discrete_actions and trained.n_actions != judged.n_actions:
            return f"it has {judged.n_actions} actions, not {trained.n_actions}"
        if trained.action_spec.shape[-1:] != judged.action_spec.shape[-1:]:
            return "its action has another shape"
        return None

    def describe(self) -> dict[str, Any]:
        """The declaration as plain data: ``results.json`` carries it, so that the report reads
        a plant's tables without importing it (or torch)."""
        return {
            "name": self.name,
            "title": self.title or self.name,
            "reference": self.reference,
            "reference_text": self.reference_text or f"`{self.reference}`",
            "metrics": [dataclasses.asdict(m) for m in self.metrics],
            "report_note": self.report_note,
            "order": self.order,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
