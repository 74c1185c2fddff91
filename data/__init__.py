"""data — dm-control tasks by name, the episode store and the sequence sampler.

``make_env("cartpole-swingup")`` with PlaNet's per-task action repeat, proprio vectors or 64×64
pixels; one compressed ``.npz`` per finished episode plus ``meta.json``, written atomically; a
seeded sampler of fixed-length chunks ``[B, L, ...]``. Imports nothing of this project's.
"""
