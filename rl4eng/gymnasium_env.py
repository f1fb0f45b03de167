"""The rl4eng plants as standard Gymnasium environments, for Stable-Baselines3 and other Gym users.

After ``import rl4eng`` (with the ``sb3`` extra installed)::

    import gymnasium
    import rl4eng  # registers the ids below

    env = gymnasium.make("rl4eng/TankLevel-v0", setpoint=6.0, action_mode="discrete")

=========================  =============  ======================================================
id                         plant          spaces (defaults)
=========================  =============  ======================================================
``rl4eng/TankLevel-v0``    ``tank``       obs Box(3) [level, level - setpoint, setpoint];
                                          action Box(0, max_inflow, (1,)) or Discrete(n rates)
``rl4eng/Battery-v0``      ``battery``    obs Box(6) [hour/24, sin, cos, charge/capacity,
                                          price now, price next]; action Discrete(3)
``rl4eng/GridWorld-v0``    ``gridworld``  obs Box(16) one-hot of the cell; action Discrete(4)
=========================  =============  ======================================================

Every keyword argument of ``gymnasium.make`` is a physical parameter of the plant's TorchRL env
(:class:`~rl4eng.plants.TankLevelEnv` and friends), so the Gymnasium env *is* that env at batch size
1: the same physics function, the same observation vector, the same reward and episode end. Why not
TorchRL's ``EnvBase.register_gym``: it exposes every key of the env (including the true physical
state) as a ``Dict`` space with a batch dimension, and its first reset fails
``gymnasium.utils.env_checker.check_env``.

``reset(seed=s)`` seeds the TorchRL env's generator with ``s`` (so the start equals that of
``TankLevelEnv(seed=s).reset()``); ``terminated`` / ``truncated`` are the env's own flags (the
battery's end of day is terminal, the tank's 100th step a truncation); ``info`` carries the
physical state (``level``, ``charge``, ``position``, ...).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as exc:  # the Gymnasium API is an optional extra
    raise ImportError(
        "rl4eng's Gymnasium envs need gymnasium: install the extra with `pip install -e '.[sb3]'`"
    ) from exc
import numpy as np

if TYPE_CHECKING:
    from rl4eng.plants import EngineeringEnv

__all__ = ["EngineeringGymEnv", "observation_bounds"]

# Keyword arguments of the TorchRL env that a single-plant Gymnasium env must not take.
_REJECTED = {
    "batch_size": "a Gymnasium env simulates one plant: use gymnasium.make_vec, or the TorchRL "
    "env (rl4eng.plants.make_env) for batches",
    "seed": "seed a Gymnasium env with env.reset(seed=...)",
}


def observation_bounds(plant: EngineeringEnv) -> tuple[np.ndarray, np.ndarray]:
    """Finite bounds ``(low, high)`` (float32) of ``plant``'s ``observation`` vector.

    They are the plant's declaration (:meth:`rl4eng.plants.Plant.observation_bounds`); a plant
    that declares none gets infinite bounds.
    """
    from rl4eng.plants import plant_of

    bounds = plant_of(plant).observation_bounds(plant)
    if bounds is None:
        n = int(plant.observation_spec["observation"].shape[-1])
        return np.full(n, -np.inf, np.float32), np.full(n, np.inf, np.float32)
    low, high = bounds
    return np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)


class EngineeringGymEnv(gymnasium.Env):
    """A Gymnasium view of one rl4eng plant: the TorchRL env at batch size 1, no second physics.

    Args:
        plant: a plant name (``"tank"``, ``"battery"``, ``"gridworld"``) or an rl4eng TorchRL env,
            whose physical parameters are reused (at batch size 1).
        render_mode: only ``None`` (nothing is rendered; the plots live in ``rl4eng.plots``).
        device: torch device of the underlying env.
        **params: physical parameters of the plant (``setpoint=6.0``, ``action_mode="discrete"``,
            ``capacity=13.5`` ...), as for the TorchRL env's constructor.

    Attributes:
        plant: the underlying TorchRL env (batch size 1); its ``level``, ``charge``, ... are the
            physical state.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        plant: str | EngineeringEnv = "tank",
        *,
        render_mode: str | None = None,
        device: str = "cpu",
        **params: Any,
    ) -> None:
        # Imported here, not at module level: ``import rl4eng`` registers the ids through this
        # module and must stay light (torchrl alone takes seconds to import).
        from rl4eng.plants import EngineeringEnv, make_env

        for key, fix in _REJECTED.items():
            if key in params:
                raise TypeError(f"{key}= is not a parameter of the Gymnasium env: {fix}")
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r} is not supported: use render_mode=None")
        if isinstance(plant, EngineeringEnv):
            if params:
                raise TypeError(
                    "give either an env instance or parameters, not both: build the env with them"
                )
            self.plant = plant.with_batch(1)
        else:
            self.plant = make_env(plant, batch_size=1, device=device, **params)
        self.render_mode = render_mode
        low, high = observation_bounds(self.plant)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        if self.plant.discrete_actions:
            self.action_space = spaces.Discrete(self.plant.n_actions)
        else:
            spec = self.plant.action_spec
            self.action_space = spaces.Box(
                float(spec.low.min()),
                float(spec.high.max()),
                shape=(1,),
                dtype=np.float32,
            )
        # One tensordict is reused for every step: only its "action" entry is read by the env.
        self._td = self.plant.reset()
        self._td["action"] = self.plant.action_spec.zero()
        self._seeded = False
        # The physical state and the tabular index go into ``info``.
        self._info_keys = [key for key in self.plant.observation_spec if key != "observation"]

    # ------------------------------------------------------------------ Gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a new episode; ``seed`` re-seeds the plant's generator (``options`` is unused).

        Returns:
            ``(observation, info)``.
        """
        super().reset(seed=seed)
        if seed is not None:
            self.plant.set_seed(int(seed))
        elif not self._seeded:
            # Gymnasium's convention: an env never seeded starts from fresh entropy.
            self.plant.set_seed(int(self.np_random.integers(2**62)))
        self._seeded = True
        td = self.plant.reset()
        return self._observation(td), self._info(td)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (an inflow array of shape ``(1,)`` or a discrete index) for one step.

        Returns:
            ``(observation, reward, terminated, truncated, info)``.
        """
        value = np.asarray(action).reshape(-1)
        if value.size != 1:
            raise ValueError(
                f"action has {value.size} values: give one (shape (1,) or a scalar index)"
            )
        if self.plant.discrete_actions:
            self._td["action"].fill_(int(value[0]))
        else:
            self._td["action"].fill_(float(value[0]))
        out = self.plant.step(self._td)["next"]
        return (
            self._observation(out),
            float(out["reward"].item()),
            bool(out["terminated"].item()),
            bool(out["truncated"].item()),
            self._info(out),
        )

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _observation(td) -> np.ndarray:
        return td["observation"][0].cpu().numpy().astype(np.float32)

    def _info(self, td) -> dict[str, Any]:
        # Plain Python numbers (NumPy arrays for vectors such as the grid position).
        info: dict[str, Any] = {}
        for key in self._info_keys:
            value = td[key][0]
            info[key] = value.item() if value.numel() == 1 else value.cpu().numpy()
        return info
