"""Collect uniform-random episodes of a dm-control task into a dataset folder (see data/store.py).

The job is ``world_model.jobs.collect_data`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.collect_data import main

if __name__ == "__main__":
    cli.run_main(main)
