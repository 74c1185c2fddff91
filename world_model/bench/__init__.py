"""world_model.bench — the planner benchmark's pieces (``planner_bench``: PlaNet-size random models, the
contenders, TorchRL's planner); scripts/bench_planner.py and benchmarks/kernel_ab.py use them."""
