"""Search a parametric policy's parameters θ with any registered optimizer, by rollouts in a model.

The job is ``world_model.jobs.policy_search`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.policy_search import main

if __name__ == "__main__":
    cli.run_main(main)
