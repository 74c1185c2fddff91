"""A tiny Gymnasium env for the tests, registered on import: a 1-D point that ends when it leaves [-1, 1].

``gym:gym_toy_env:ToyPoint-v0`` (Box observation ``[x, v]``, Box action ``[-1, 1]``: a velocity) is how the
tests name it, the way a user names an env of their own module. Two more ids reuse it with other spaces:
``ToyPointDict-v0`` (a Dict observation ``{"pos", "vel"}``) and ``ToyPointUnbounded-v0`` (an action Box with
infinite bounds, which ``GymEnv`` refuses).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

MAX_STEPS = 100  # the registered max_episode_steps: GymEnv's default cap
STEP = 0.1  # how far a full action moves the point


class ToyPoint(gymnasium.Env):
    """x' = x + STEP * a; reward -|x|; terminated once |x| > 1; x0 uniform in [-0.1, 0.1]."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, obs: str = "box", bounded: bool = True, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        bound = 1.0 if bounded else np.inf
        self.action_space = spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)
        box = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.observation_space: spaces.Space = (
            spaces.Dict({"pos": box, "vel": box})
            if obs == "dict"
            else spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        )
        self._dict = obs == "dict"
        self.x = self.v = 0.0

    def _obs(self) -> Any:
        if self._dict:
            return {"pos": np.array([self.x]), "vel": np.array([self.v])}
        return np.array([self.x, self.v])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.x, self.v = float(self.np_random.uniform(-0.1, 0.1)), 0.0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        self.v = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        self.x += STEP * self.v
        return self._obs(), -abs(self.x), abs(self.x) > 1.0, False, {}


for _id, _kwargs in (
    ("ToyPoint-v0", {}),
    ("ToyPointDict-v0", {"obs": "dict"}),
    ("ToyPointUnbounded-v0", {"bounded": False}),
):
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=ToyPoint, kwargs=_kwargs, max_episode_steps=MAX_STEPS)
