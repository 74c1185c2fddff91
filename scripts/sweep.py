"""Run a grid of tasks × optimizers × seeds of one job, here or on Ray, and summarize it.

The job is ``world_model.jobs.sweep`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.sweep import main

if __name__ == "__main__":
    cli.run_main(main)
