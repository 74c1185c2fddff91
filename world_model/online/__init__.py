"""The online loop as a library object: learn a world model while planning through it in a real environment.

``OnlineLoop`` (``loop.py``) is built from the dataclass configs (the model's ``RSSMConfig``, the training's
``TrainConfig``, ``PlanConfig`` and ``LoopConfig`` from ``config.py``), an environment, an episode store, the run
folder and a recorder, with an explicit resume state (``LoopState``). ``run()`` goes to the end; ``start()`` and
one ``episode()`` call per planned episode let a notebook step it and look in between. ``curve.py`` holds the
run's ``curve.csv``/``curve.png``. The train-agent job only turns flags into these and calls ``run()``.
"""

from world_model.online.config import LoopConfig, PlanConfig
from world_model.online.curve import read_curve, write_curve
from world_model.online.loop import LoopResult, LoopState, OnlineLoop

__all__ = ["LoopConfig", "LoopResult", "LoopState", "OnlineLoop", "PlanConfig", "read_curve", "write_curve"]
