"""The online PlaNet loop: learn a world model while planning through it on a real dm-control task.

The job is ``world_model.jobs.train_agent`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.train_agent import main

if __name__ == "__main__":
    cli.run_main(main)
