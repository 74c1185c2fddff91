"""Benchmark the latent planner at PlaNet settings against this machine's matmul peak, TorchRL and a plain loop.

The job is ``world_model.jobs.bench_planner`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.bench_planner import main

if __name__ == "__main__":
    cli.run_main(main)
