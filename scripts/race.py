"""The policy-search race: every optimizer on 2-D terrains at an equal evaluation budget.

The job is ``world_model.jobs.race`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.race import main

if __name__ == "__main__":
    cli.run_main(main)
