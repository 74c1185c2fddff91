"""world_model.sim — MuJoCo itself as a model: the true simulator as a planner ``Evaluator``.

``simulator`` (``SimulatorEvaluator``: batched ``mujoco.rollout`` from the environment's current physics
state), and per task, vectorized over a batch of states: ``rewards`` (the suite's reward functions) and
``observations`` (the suite's observation functions).
"""
