"""world_model.sim — MuJoCo itself as a model: the true simulator as a planner ``Evaluator``.

dm-control: ``simulator`` (``SimulatorEvaluator``: batched ``mujoco.rollout`` from the environment's current
physics state), and per task, vectorized over a batch of states: ``rewards`` (the suite's reward functions)
and ``observations`` (the suite's observation functions).

Gymnasium: ``gym_simulator`` (``gym_simulator_for`` picks ``GymSimulatorEvaluator``, batched
``mujoco.rollout`` for HalfCheetah/Hopper/Walker2d/Ant/Swimmer-v5, or ``DeepCopySimulatorEvaluator``, which
steps deep copies of any other env) and ``gym_rewards`` (those five envs' rewards and health terminations,
vectorized over a batch of env steps). Both need the optional ``gymnasium`` only through the env given.
"""
