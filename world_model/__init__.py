"""world_model — the models the planner searches in, each an ``planner.Evaluator``.

A PlaNet-style RSSM (GRU deterministic state + Gaussian stochastic state, encoder, decoder,
reward head) trained on stored trajectories, whose latent evaluator imagines N candidate futures
in one batch (``fast``: the whole imagination as fused matmul kernels in ``kernels.c``, built on first
use by ``ckernels``, with a plain-torch fallback); MuJoCo itself as a ground-truth evaluator; and
analytic toy worlds (LQR, point mass) with known optima for tests; what the scripts share (``cli``:
errors, exit codes, atomic files; ``recording``: rerun, imported there only; ``presets``: the one preset
table); and ``jobs``, every entry point as an importable ``parse_args``/``main``. Imports ``planner`` (the
protocol it implements) and ``data`` (the jobs' environments and episode store).
"""
