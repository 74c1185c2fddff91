"""Train the PlaNet-style RSSM world model on a dataset folder (see world_model/learned/training.py).

The job is ``world_model.jobs.train_model`` (its flags: ``--help``); this file only runs it.
"""

from world_model import cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model.jobs.train_model import main

if __name__ == "__main__":
    cli.run_main(main)
