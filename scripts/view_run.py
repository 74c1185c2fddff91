"""Open a run's recording in the rerun viewer, or render a screenshot of it without a display.

The job is ``world_model.jobs.view_run`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.view_run import main

if __name__ == "__main__":
    cli.run_main(main)
