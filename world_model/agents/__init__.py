"""world_model.agents — what acts in a real environment with a model, and policy search in a model.

``agent`` (``LatentAgent``: filters the belief and plans through the learned model; ``SimulatorAgent``:
plans through MuJoCo from the true state), ``policy_eval`` (policy evaluators over ``[N, dim θ]`` in
the learned model, MuJoCo and the toy worlds; the fixed-policy controller and the policy prior),
``episodes`` (``play_episodes``: an agent's episodes in the real environment, recorded, as run-mpc plays them)
and ``search_setup`` (``build_search``: a policy search's environment, policy and evaluator from a ``SearchSpec``).
"""
