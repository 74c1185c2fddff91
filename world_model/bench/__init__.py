"""world_model.bench — the benchmarks' library pieces.

``planner_bench``: the planner benchmark's PlaNet-size random models, the contenders and TorchRL's planner
(scripts/bench_planner.py and benchmarks/kernel_ab.py use them); ``tables``: the reports' mean ± standard
error cells (benchmarks/six-tasks/summarize_six.py and compare_attempts.py).
"""
