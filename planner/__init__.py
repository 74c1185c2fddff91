"""planner — search over candidates through one ``Evaluator`` protocol.

Batched ask/tell optimizers (CEM, iCEM, MPPI, random shooting, and the policy-search families of
Kochenderfer, Wheeler & Wray ch. 10: GA, rank ES, OpenAI ES, CMA-ES, local search, Hooke-Jeeves,
Nelder-Mead), the ``optimize`` driver with a per-iteration callback, the receding-horizon MPC
controller, ``presets`` (a planning budget in the optimizers' shared vocabulary) and ``policies`` (parametric
feedback policies for policy-space search). Candidates are batch first: ``[N, *shape]`` (``[N, H, A]`` action sequences,
``[N, dim θ]`` policies), ``[E, N, *shape]`` for several environments. This package imports only
torch and numpy — never ``world_model`` or ``data``.
"""

from planner.mpc import MPC, Plan
from planner.optimizers import OPTIMIZERS, Optimizer, make_optimizer
from planner.protocols import Evaluator, Rollout, RolloutEvaluator, batch_dims
from planner.search import SearchResult, optimize

__all__ = [
    "OPTIMIZERS",
    "Evaluator",
    "MPC",
    "Optimizer",
    "Plan",
    "Rollout",
    "RolloutEvaluator",
    "SearchResult",
    "batch_dims",
    "make_optimizer",
    "optimize",
]
