"""The batched, seeded TorchRL environment that every rl4eng plant builds on.

An :class:`EngineeringEnv` simulates ``batch_size`` independent plants with one set of tensor
operations per step: batch size 1 is the same code path as batch size 65536. The plant state lives
in tensors on the env (the env is *stateful*, like a Gymnasium env), the randomness comes from the
env's own :class:`torch.Generator`, and a partial reset (the ``"_reset"`` mask that TorchRL's
collectors send) re-draws only the plants that finished.

Every env writes the same keys, so agents, baselines and the evaluation harness never special-case
an environment:

``observation``
    float vector for neural agents.
``state``
    integer index for tabular agents (``env.n_states`` values).
``step_count``
    steps taken in the current episode (the finite-horizon optimum and the PID read it).
plus the env's physical quantities (``level``, ``charge``, ``position``, ...) under their own names,
so that baselines and the exact optimum read physics, not feature vectors.

Subclasses implement four hooks: :meth:`_make_specs`, :meth:`_init_state`, :meth:`_advance` and
:meth:`_observe`, and declare their physical parameters once in :attr:`EngineeringEnv.parameters`
(a table of :class:`~rl4eng.plants.params.Param`: doc with the unit, allowed range), which the
config schema and ``--help`` read too.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase

from rl4eng.plants.params import Param, args_section, bind_to_signature, check_values

__all__ = ["EngineeringEnv", "check_positive", "check_range", "training_starts"]


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``value`` is positive (or zero if allowed)."""
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}={value!r} is invalid: it must be {bound}")


def check_range(
    name: str, value: float, low: float, high: float, *, low_open: bool = False
) -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``low <= value <= high`` (``low < value`` if open)."""
    ok = (low < value if low_open else low <= value) and value <= high
    if not ok:
        left = "(" if low_open else "["
        raise ValueError(f"{name}={value!r} is out of range: it must lie in {left}{low}, {high}]")


def _out_of_range(action: torch.Tensor, n: int) -> bool:
    """True when some entry of ``action`` lies outside ``[0, n - 1]``."""
    if action.dtype == torch.bool or action.is_floating_point() or action.is_complex():
        # Not an index tensor (NaN would hide other entries from a min/max): the plain test.
        return bool(((action < 0) | (action >= n)).any())
    if action.numel() == 0:
        return False
    # Integer actions: one min/max pass; two comparisons, an or and an any on bool tensors cost
    # about 4x more at 65536 plants.
    low, high = torch.aminmax(action)
    return low.item() < 0 or high.item() >= n


class EngineeringEnv(EnvBase):
    """Base class of the rl4eng plants: batched, seeded, stateful, with partial reset.

    Args:
        batch_size: number of independent plants (an int) or a batch shape.
        device: where every tensor of the env lives.
        seed: seed of the env's own random generator (initial states, noise).
        check_actions: reject NaN and out-of-range discrete actions with a ``ValueError``
            (continuous actions outside their bounds are always clipped, see :meth:`_clip_action`);
            a declared plant then also refuses a NaN state or a non-finite reward
            (:class:`~rl4eng.errors.PlantError`).
        params: the subclass's physical parameters, kept so :meth:`with_batch` can rebuild it.
    """

    #: registry name, e.g. ``"tank"``.
    name: ClassVar[str] = ""
    #: names of the tensor attributes holding the plant state besides ``step_count`` (e.g.
    #: ``("level", "measured_level")``): what :meth:`get_plant_state` saves for a checkpoint.
    plant_state_keys: ClassVar[tuple[str, ...]] = ()
    #: name -> :class:`~rl4eng.plants.params.Param` of each keyword argument of ``__init__``
    #: (besides the runtime ones): what it is with its unit and its allowed range. The defaults
    #: and types are the signature's, read into the table when the class is created; the
    #: docstring's ``Args:``, the ``env=<name>`` config schema and ``--help`` are made from it.
    #: Empty (this default): the env checks its arguments itself and its docstring's ``Args:``
    #: documents them.
    parameters: ClassVar[Mapping[str, Param]] = {}
    batch_locked = True

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "parameters" in vars(cls) and cls.parameters:
            cls.parameters = bind_to_signature(cls.parameters, cls.__init__, where=cls.__name__)
            if cls.__doc__ and not re.search(r"^\s*Args:\s*$", cls.__doc__, re.MULTILINE):
                cls.__doc__ = f"{cls.__doc__.rstrip()}\n\n{args_section(cls.parameters)}\n"

    @classmethod
    def check_parameters(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """Each of :attr:`parameters` from ``values`` (or its default), checked and converted.

        Only the rule of each parameter alone; rules between parameters are the env's own.

        Raises:
            ValueError: one line naming the parameter, its value and its allowed range.
        """
        return check_values(cls.parameters, values)

    def __init__(
        self,
        *,
        batch_size: int | Sequence[int] = 1,
        device: str | torch.device = "cpu",
        seed: int = 0,
        check_actions: bool = True,
        params: dict[str, Any] | None = None,
    ) -> None:
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size)
        if len(batch_size) == 0 or any(b <= 0 for b in batch_size):
            raise ValueError(
                f"batch_size={tuple(batch_size)} is invalid: give a positive int or shape"
            )
        super().__init__(device=device, batch_size=batch_size)
        #: the physical parameters the env was built with (without batch size, device, seed).
        self.params = dict(params or {})
        self.check_actions = check_actions
        self.rng = torch.Generator(device=self.device)
        self.step_count = torch.zeros(batch_size, dtype=torch.int64, device=self.device)
        self._make_specs()
        flag = Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=batch_size
        )
        self.set_seed(seed)

    # ------------------------------------------------------------------ hooks for subclasses
    def _make_specs(self) -> None:
        """Set ``observation_spec``, ``action_spec`` and ``reward_spec``."""
        raise NotImplementedError

    def _init_state(self, mask: torch.Tensor | None) -> None:
        """Draw a fresh initial state for the plants where ``mask`` is true (all if ``None``)."""
        raise NotImplementedError

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Apply ``action`` to every plant; return ``(reward, terminated)`` with shape ``batch``."""
        raise NotImplementedError

    def _observe(self) -> dict[str, torch.Tensor]:
        """Return the observation entries (``observation``, ``state`` and physical keys)."""
        raise NotImplementedError

    max_steps: int

    # ------------------------------------------------------------------ helpers
    @property
    def steady_state_action_index(self) -> int | None:
        """Where in ``observation`` the env puts the action that holds the plant at its target.

        The feedforward the ``feedforward`` model (``algo.model=feedforward``) adds its learnt
        feedback to (in the action's units); ``None`` (this default): the env observes no such
        estimate.
        """
        return None

    @property
    def tracking_error_index(self) -> int | None:
        """Where in ``observation`` the env puts its (filtered) tracking error, the quantity a
        feedback acts on (``None``, this default: none)."""
        return None

    @property
    def n_states(self) -> int:
        """Number of values of the discrete ``state`` index."""
        return int(self.observation_spec["state"].space.n)

    @property
    def discrete_actions(self) -> bool:
        """True when the action is an index into a finite set of actions."""
        return self.action_spec.dtype == torch.int64

    @property
    def n_actions(self) -> int:
        """Number of discrete actions (only for discrete action modes)."""
        if not self.discrete_actions:
            raise AttributeError(f"{type(self).__name__} has continuous actions")
        return int(self.action_spec.space.n)

    def _check_discrete_action(self, action: torch.Tensor, n: int) -> torch.Tensor:
        # Rule: a discrete action outside {0, ..., n-1} is a caller bug and is rejected.
        if self.check_actions and _out_of_range(action, n):
            bad = action[(action < 0) | (action >= n)][0].item()
            raise ValueError(f"action index {bad} is out of range: it must lie in [0, {n - 1}]")
        return action

    def _clip_action(self, action: torch.Tensor, low: float, high: float) -> torch.Tensor:
        # Rule: a continuous action is clipped to its bounds (an actuator saturates); a NaN
        # action is rejected, since no physical actuator value corresponds to it.
        # amax propagates NaN and is one vectorised pass; isnan(...).any() is two slow passes
        # (about 10x slower at 65536 plants).
        if self.check_actions and action.is_floating_point() and bool(torch.isnan(action.amax())):
            raise ValueError("action contains NaN: the policy produced an invalid action")
        return action.clamp(low, high)

    def _done_entries(self, terminated: torch.Tensor) -> dict[str, torch.Tensor]:
        truncated = (self.step_count >= self.max_steps) & ~terminated
        return {
            "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
            "done": (terminated | truncated).unsqueeze(-1),
        }

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(self.batch_size)
        self._init_state(mask)
        if mask is None:
            self.step_count.zero_()
        else:
            self.step_count.masked_fill_(mask, 0)
        out = self._observe()
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward, terminated = self._advance(tensordict.get("action"))
        self.step_count += 1
        out = self._observe()
        out["reward"] = reward.unsqueeze(-1)
        out.update(self._done_entries(terminated))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng.manual_seed(int(seed))

    # ------------------------------------------------------------------ checkpointing
    def get_plant_state(self) -> dict[str, torch.Tensor]:
        """Copies of the plant-state tensors and the generator state (a plain dict of tensors).

        With :meth:`set_plant_state`, a stopped training run continues exactly where it stopped:
        same plants mid-episode, same upcoming random draws.
        """
        state = {
            name: getattr(self, name).clone() for name in ("step_count", *self.plant_state_keys)
        }
        state["rng"] = self.rng.get_state()
        return state

    def set_plant_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore what :meth:`get_plant_state` returned (same plant, same batch size)."""
        for name in ("step_count", *self.plant_state_keys):
            current, value = getattr(self, name), state[name]
            if value.shape != current.shape:
                raise ValueError(
                    f"plant state {name!r} has shape {tuple(value.shape)}, this env "
                    f"{tuple(current.shape)}: the checkpoint is of another batch size"
                )
            # A new tensor, not an in-place copy: caches keyed on the tensor's identity (the grid
            # world's cell memo) see that the state changed.
            setattr(self, name, value.to(device=current.device, dtype=current.dtype).clone())
        self.rng.set_state(state["rng"])

    # ------------------------------------------------------------------ chosen states
    def place(self, **state: Any) -> TensorDictBase:
        """Put every plant in a chosen state and return its observation, as a reset would.

        Policy views and trajectories from a start the user picks (``eval.start``) go through
        this: ``env.place(level=2.0)`` puts every tank at 2 m, ``env.place(charge=c,
        step_count=h)`` each battery at its own charge and hour (tensors of the batch shape).

        Args:
            **state: values of :attr:`plant_state_keys` and ``step_count``: a number, a list
                (one value per plant, or the trailing shape, e.g. a grid cell ``[x, y]``) or a
                tensor that broadcasts to the state tensor. A key inside a bounded observation
                spec (the tank's ``level``, the battery's ``charge``) must lie in its bounds.

        Raises:
            ValueError: an unknown key, or a value out of range (the message names both).
        """
        known = ("step_count", *self.plant_state_keys)
        for name, value in state.items():
            if name not in known:
                raise ValueError(
                    f"{name!r} is not a state of the {self.name}: choose from {', '.join(known)}"
                )
            current = getattr(self, name)
            value = torch.as_tensor(value, device=current.device)
            spec = self.observation_spec.get(name, None)
            low, high = getattr(getattr(spec, "space", None), "low", None), None
            if low is not None:
                low, high = float(spec.space.low.min()), float(spec.space.high.max())
                if bool((value < low).any() or (value > high).any()):
                    raise ValueError(
                        f"{name}={value.tolist()} is out of range: it must lie in [{low:g}, {high:g}]"
                    )
            if name == "step_count" and bool(((value < 0) | (value >= self.max_steps)).any()):
                raise ValueError(
                    f"step_count={value.tolist()} is out of range: it must lie in "
                    f"[0, {self.max_steps - 1}]"
                )
            setattr(self, name, value.to(current.dtype).expand_as(current).clone())
        self._placed(set(state))
        out = self._observe()
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _placed(self, names: set[str]) -> None:
        """Hook of :meth:`place`: bring derived state in line with the state just placed."""

    def with_batch(self, batch_size: int | Sequence[int], *, seed: int = 0) -> EngineeringEnv:
        """A new env with the same physical parameters, ``batch_size`` plants and ``seed``."""
        return type(self)(
            **self.params,
            batch_size=batch_size,
            device=self.device,
            seed=seed,
            check_actions=self.check_actions,
        )

    # ------------------------------------------------------------------ random draws
    def _uniform(self, low: float, high: float, shape: torch.Size | None = None) -> torch.Tensor:
        shape = self.batch_size if shape is None else shape
        u = torch.rand(shape, generator=self.rng, device=self.device)
        return low + (high - low) * u

    def _normal(self, std: float) -> torch.Tensor:
        return std * torch.randn(self.batch_size, generator=self.rng, device=self.device)

    # ------------------------------------------------------------------ evaluation support
    def episode_metrics(
        self, trajectory: TensorDictBase, alive: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Engineering metrics of each episode of ``trajectory`` (one value per plant).

        Args:
            trajectory: stacked transitions, shape ``(*batch, time)``.
            alive: ``(*batch, time)`` mask of the transitions inside the first episode.
        """
        return {}


def training_starts(env: EngineeringEnv, n: int, seed: int, *, key: str) -> torch.Tensor:
    """``n`` initial values of ``key`` from the env's own start distribution, drawn with ``seed``.

    The tuned baselines tune on these (a training seed), never on the evaluation starts.

    Returns:
        ``env``'s ``key`` (e.g. the tank's initial ``"level"``, in m) at reset, shape ``(n,)``.
    """
    td = env.with_batch(n, seed=seed).reset()
    return td.get(key)[..., 0]
