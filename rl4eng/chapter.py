"""The chapter's own code, verbatim (only renamed where it would shadow ours): one copy.

Two users: the tests, where these classes are numpy oracles (our batched TorchRL plants, forced to
the same start state and driven by the same actions, must reproduce their states and rewards),
and the speed benchmark's plain-Python row (one plant stepped in a Python loop, the reference a
plain simulation reaches). Renamed: ``TankLevelEnv`` -> :class:`ChapterTankLevelEnv`,
``BatteryEnv`` -> :class:`ChapterBatteryEnv`, ``PIDController`` -> :class:`ChapterPIDController`.
Their resets draw from the global ``np.random`` (as in the chapter). The chapter's Gymnasium tank,
:class:`TankLevelGymEnv`, is defined only where gymnasium is installed (``GYM_AVAILABLE``), as
there. Nothing else in the package imports this module.
"""

# ruff: noqa: NPY002, E741 (the chapter's global np.random draws and its variable names)

from __future__ import annotations

import numpy as np

try:  # the chapter's Gymnasium tank needs gymnasium (the sb3 extra)
    import gymnasium as gym
    from gymnasium import spaces

    GYM_AVAILABLE = True
except ImportError:
    GYM_AVAILABLE = False

__all__ = [
    "GYM_AVAILABLE",
    "ChapterBatteryEnv",
    "ChapterPIDController",
    "ChapterTankLevelEnv",
    "SimpleGridWorld",
    "TankLevelGymEnv",
]


class SimpleGridWorld:
    """
    A simple 4x4 grid world.
    - Agent starts at (0,0)
    - Goal is at (3,3) with reward +10
    - Pit at (1,1) with reward -10
    - Each step costs -0.1 (encourages efficiency)
    """

    def __init__(self):
        self.size = 4
        self.goal = (3, 3)
        self.pit = (1, 1)
        self.reset()

    def reset(self):
        """Reset to starting position."""
        self.position = (0, 0)
        return self.position

    def step(self, action):
        """
        Take an action: 0=up, 1=right, 2=down, 3=left
        Returns: (new_state, reward, done)
        """
        x, y = self.position

        # Move based on action
        if action == 0:  # up
            y = min(y + 1, self.size - 1)
        elif action == 1:  # right
            x = min(x + 1, self.size - 1)
        elif action == 2:  # down
            y = max(y - 1, 0)
        elif action == 3:  # left
            x = max(x - 1, 0)

        self.position = (x, y)

        # Calculate reward
        if self.position == self.goal:
            return self.position, 10.0, True
        elif self.position == self.pit:
            return self.position, -10.0, True
        else:
            return self.position, -0.1, False

    def get_actions(self):
        return [0, 1, 2, 3]  # up, right, down, left


class ChapterTankLevelEnv:
    """
    Tank level control environment.

    State: discretized level (0-10, in 20 bins)
    Actions: inlet flow rate (low, medium, high)
    Reward: negative squared error from setpoint
    """

    def __init__(self, setpoint=5.0, dt=0.5, max_steps=100):
        # Tank parameters
        self.A = 1.0  # Cross-sectional area
        self.k = 0.5  # Outlet coefficient

        # Control parameters
        self.setpoint = setpoint
        self.dt = dt
        self.max_steps = max_steps

        # State discretization (20 bins from 0 to 10)
        self.n_states = 20
        self.level_min = 0.0
        self.level_max = 10.0

        # Action space: 5 discrete flow rates
        self.flow_rates = [0.0, 0.5, 1.0, 1.5, 2.0]

        self.reset()

    def reset(self):
        """Reset to random initial level."""
        self.level = np.random.uniform(1.0, 9.0)  # noqa: NPY002
        self.steps = 0
        return self._discretize_state(self.level)

    def _discretize_state(self, level):
        """Convert continuous level to discrete state."""
        level = np.clip(level, self.level_min, self.level_max)
        bin_idx = int(
            (level - self.level_min) / (self.level_max - self.level_min) * (self.n_states - 1)
        )
        return min(bin_idx, self.n_states - 1)

    def step(self, action):
        """
        Take an action (set inlet flow rate).
        Returns: (state, reward, done)
        """
        F_in = self.flow_rates[action]

        # Simulate tank dynamics (Euler integration)
        F_out = self.k * np.sqrt(max(self.level, 0))
        dh_dt = (F_in - F_out) / self.A
        self.level = max(0, self.level + dh_dt * self.dt)

        # Calculate reward (negative squared error)
        error = self.level - self.setpoint
        reward = -(error**2)

        # Add small penalty for large flow changes (smooth control)
        reward -= 0.01 * F_in**2

        self.steps += 1
        done = self.steps >= self.max_steps

        return self._discretize_state(self.level), reward, done

    def get_actions(self):
        return list(range(len(self.flow_rates)))

    def get_continuous_level(self):
        """Get the actual continuous level (for plotting)."""
        return self.level


class ChapterBatteryEnv:
    """
    Battery energy management environment.

    State: (hour_of_day, battery_level)
    Actions: charge, hold, discharge
    Reward: negative cost (minimize buying at high prices)
    """

    def __init__(self, capacity=10.0, charge_rate=2.0, efficiency=0.9):
        self.capacity = capacity
        self.charge_rate = charge_rate
        self.efficiency = efficiency

        # Discretize battery level into 10 bins
        self.n_battery_states = 11  # 0%, 10%, ..., 100%

        # 24 hours in a day
        self.n_hours = 24

        # Price profile (simplified): cheap at night, expensive afternoon
        self.prices = self._generate_price_profile()

        # Base load (energy needed regardless of battery)
        self.base_load = 1.0

        self.reset()

    def _generate_price_profile(self):
        """Generate realistic daily price profile."""
        hours = np.arange(24)
        # Low at night (0-6), rising morning, peak afternoon (14-18), declining evening
        prices = 0.05 + 0.10 * np.exp(-((hours - 16) ** 2) / 20) + 0.03 * np.sin(hours * np.pi / 12)
        return prices

    def reset(self):
        """Reset to start of day with random battery level."""
        self.hour = 0
        self.battery = np.random.uniform(0.2, 0.8) * self.capacity  # noqa: NPY002
        return self._get_state()

    def _get_state(self):
        """Return discretized state (hour, battery_level_bin)."""
        battery_bin = int(self.battery / self.capacity * (self.n_battery_states - 1))
        battery_bin = np.clip(battery_bin, 0, self.n_battery_states - 1)
        return (self.hour, battery_bin)

    def step(self, action):
        """
        Take action: 0=charge, 1=hold, 2=discharge
        """
        price = self.prices[self.hour]

        # Calculate energy flows
        if action == 0:  # Charge
            energy_bought = self.charge_rate
            energy_stored = energy_bought * self.efficiency
            self.battery = min(self.capacity, self.battery + energy_stored)
            grid_energy = self.base_load + energy_bought
        elif action == 1:  # Hold
            grid_energy = self.base_load
        else:  # Discharge
            energy_available = min(self.battery, self.charge_rate)
            self.battery -= energy_available
            # Use battery energy to offset base load
            grid_energy = max(0, self.base_load - energy_available * self.efficiency)

        # Cost = price * energy from grid
        cost = price * grid_energy
        reward = -cost  # Minimize cost

        self.hour += 1
        done = self.hour >= self.n_hours

        return self._get_state(), reward, done

    def get_actions(self):
        return [0, 1, 2]  # charge, hold, discharge

    def get_battery_level(self):
        return self.battery

    def get_price(self, hour):
        return self.prices[hour]


if GYM_AVAILABLE:

    class TankLevelGymEnv(gym.Env):
        """
        Tank level control as a Gymnasium environment.

        This uses continuous state and action spaces,
        suitable for deep RL algorithms like PPO.
        """

        metadata = {"render_modes": ["human"]}

        def __init__(self, setpoint=5.0, dt=0.5, max_steps=100):
            super().__init__()

            # Tank parameters
            self.A = 1.0
            self.k = 0.5
            self.setpoint = setpoint
            self.dt = dt
            self.max_steps = max_steps

            # Continuous action space: flow rate from 0 to 2
            self.action_space = spaces.Box(low=0.0, high=2.0, shape=(1,), dtype=np.float32)

            # Continuous observation: [level, error, setpoint]
            self.observation_space = spaces.Box(
                low=np.array([0.0, -10.0, 0.0]), high=np.array([10.0, 10.0, 10.0]), dtype=np.float32
            )

            self.level = 5.0
            self.steps = 0

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.level = self.np_random.uniform(1.0, 9.0)
            self.steps = 0
            return self._get_obs(), {}

        def _get_obs(self):
            error = self.level - self.setpoint
            return np.array([self.level, error, self.setpoint], dtype=np.float32)

        def step(self, action):
            F_in = float(action[0])
            F_in = np.clip(F_in, 0.0, 2.0)

            # Simulate tank dynamics
            F_out = self.k * np.sqrt(max(self.level, 0))
            dh_dt = (F_in - F_out) / self.A
            self.level = max(0, min(10, self.level + dh_dt * self.dt))

            # Reward: negative squared error + small control penalty
            error = self.level - self.setpoint
            reward = -(error**2) - 0.01 * F_in**2

            self.steps += 1
            terminated = False
            truncated = self.steps >= self.max_steps

            return self._get_obs(), reward, terminated, truncated, {}

else:
    TankLevelGymEnv = None


class ChapterPIDController:
    """Simple PID controller."""

    def __init__(self, Kp, Ki, Kd, setpoint, dt):
        self.Kp = Kp
        self.Ki = Ki
        self.Kd = Kd
        self.setpoint = setpoint
        self.dt = dt
        self.integral = 0
        self.prev_error = 0

    def compute(self, measurement):
        error = self.setpoint - measurement

        # PID terms
        P = self.Kp * error
        self.integral += error * self.dt
        I = self.Ki * self.integral  # noqa: E741
        D = self.Kd * (error - self.prev_error) / self.dt

        self.prev_error = error

        # Output (clipped to valid flow rates)
        output = P + I + D
        return np.clip(output, 0, 2.0)
