"""Aggregate several runs (seeds) into one table: mean ± standard error per task.

The job is ``world_model.jobs.summarize`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.summarize import main

if __name__ == "__main__":
    cli.run_main(main)
