"""Run the receding-horizon agent on a real dm-control task, planning through a model.

The job is ``world_model.jobs.run_mpc`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.run_mpc import main

if __name__ == "__main__":
    cli.run_main(main)
