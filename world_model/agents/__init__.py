"""world_model.agents — what acts in a real environment with a model, and policy search in a model.

``agent`` (``LatentAgent``: filters the belief and plans through the learned model; ``SimulatorAgent``:
plans through MuJoCo from the true state) and ``policy_eval`` (policy evaluators over ``[N, dim θ]`` in
the learned model, MuJoCo and the toy worlds; the fixed-policy controller and the policy prior).
"""
