"""world_model — the models the planner searches in, each a ``planner.Evaluator``, and the jobs that use them.

Sorted by kind of model: ``learned`` (the PlaNet-style RSSM, its training, checkpoints and the latent
evaluator with its fused C imagination), ``sim`` (MuJoCo itself as a model, with per-task vectorized
rewards and observations), ``toy`` (analytic worlds with known optima, the race terrains). Beside
them: ``agents`` (what acts in an environment through a model; policy evaluators), ``online`` (the online
loop as a library object), ``api`` (the Python API: one call per thing a user does), ``bench`` (the
planner benchmark's pieces), ``jobs`` (every entry point as an importable ``parse_args``/``main``),
``dist`` (sweeps, collection and sharded policy search on Ray, imported there only), ``sweep`` (a
grid's runs and their resume rules, without Ray), ``presets`` (the one preset table), ``policy_files``,
``video`` (episode GIFs), ``cli`` (what the jobs share) and ``recording`` (rerun, imported there only).
Imports ``planner`` (the protocol it implements) and ``data`` (the jobs' environments and episode store).
"""
