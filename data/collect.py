"""Recording episodes in the store's layout (see ``data.store``), and the uniform-random policy.

``run_episode(env, act)`` plays one episode and returns ``{obs|pixels, action, reward, terminated}``
with T + 1 rows: row 0 is the reset observation with a zero action and reward, row t the action taken
after observation t-1 (as executed, i.e. clipped to the bounds), its reward and observation t;
``terminated`` (0-d bool) says the env itself ended the episode (its ``terminated`` after the last
step), not the step cap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]


def episode_seeds(seed: int, index: int) -> tuple[int, int]:
    """Two independent seeds (initial state, policy) for episode ``index`` of a run seeded ``seed``.

    Derived from ``(seed, index)`` alone, so a collection that stops and is resumed at episode
    ``index`` records exactly the episodes one uninterrupted run would have.
    """
    a, b = np.random.SeedSequence([int(seed), int(index)]).generate_state(2)
    return int(a), int(b)


def random_policy(env: Any, seed: int) -> Policy:
    """Uniform random actions within ``env``'s bounds from a seeded numpy Generator (ignores observations)."""
    rng = np.random.default_rng(seed)
    low = np.asarray(env.action_low, dtype=np.float32)
    high = np.asarray(env.action_high, dtype=np.float32)

    def act(obs: np.ndarray) -> np.ndarray:
        return rng.uniform(low, high).astype(np.float32)

    return act


def run_episode(env: Any, act: Policy, seed: int | None = None) -> dict[str, np.ndarray]:
    """Play one episode of ``env`` with ``act(obs) -> action``; ``seed`` reseeds the initial state.

    Returns ``obs`` [T+1, D] float32 (or ``pixels`` [T+1, H, W, 3] uint8), ``action`` [T+1, A]
    float32, ``reward`` [T+1] float32 and ``terminated``, a 0-d bool array: the env's ``terminated``
    after the last step (False for an env without the attribute).
    """
    obs = env.reset(seed=seed)
    low = np.asarray(env.action_low, dtype=np.float32)
    high = np.asarray(env.action_high, dtype=np.float32)
    observations = [obs]
    actions = [np.zeros(env.action_shape, dtype=np.float32)]
    rewards = [0.0]
    done = False
    while not done:
        action = np.asarray(act(obs), dtype=np.float32)
        if action.shape != tuple(env.action_shape):
            got, want = list(action.shape), list(env.action_shape)
            raise ValueError(f"policy returned an action of shape {got}, expected {want}")
        action = np.clip(action, low, high)  # record what the env executes
        obs, reward, done = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
    key = "pixels" if env.obs_kind == "pixels" else "obs"
    obs_dtype = np.uint8 if key == "pixels" else np.float32
    return {
        key: np.stack(observations).astype(obs_dtype, copy=False),
        "action": np.stack(actions),
        "reward": np.asarray(rewards, dtype=np.float32),
        "terminated": np.array(bool(getattr(env, "terminated", False))),
    }
