"""How fast the Q heads learn a return, as a function of head updates and the target's Polyak rate (issue 35, item 3).

    python benchmarks/q_propagation.py --model RUN --json OUT.json [--updates 2000] [--every 250] [--tau 0.01 0.05 0.2]

RUN is a train-agent folder of a model with Q heads (``--q-heads``) and its episodes (``RUN/data``). Its world model is
kept as it is; for each τ the Q heads, their target and the actor start afresh (seeded) and take ``--updates``
value-only updates (``training.q_losses`` on the filtered states of the preset's batches from the run's data, what
``--value-updates`` adds to every model update). Every ``--every`` updates, on the run's last 5 episodes:
Q(s_t, π(s_t)) against the discounted return the data earned after s_t (``diagnosis.value_calibration``, the first
half of each episode), its ratio and correlation. The data's return is the noisy behaviour's, a lower bound on the
planner's; the figure of merit is how many updates the ratio takes to level off.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported


def calibrate(model: Any, episodes: list[Any], discount: float) -> dict[str, float]:
    from world_model.learned import diagnosis

    rows = [diagnosis.value_calibration(model, ep, discount, ep.obs.shape[0] // 2) for ep in episodes]
    return {k: sum(r[k] for r in rows) / len(rows) for k in ("value_mean", "return_mean", "ratio", "corr")}


def main(argv: list[str] | None = None) -> int:
    p = _cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="a train-agent folder of a model with Q heads")
    p.add_argument("--json", type=Path, required=True, help="where the results go (written atomically)")
    p.add_argument("--updates", type=_cli.positive_int, default=2000, help="value-only updates per τ (2000)")
    p.add_argument("--every", type=_cli.positive_int, default=250, help="updates between measurements (250)")
    p.add_argument("--tau", type=float, nargs="+", default=[0.01, 0.05, 0.2], help="Polyak rates to compare")
    p.add_argument("--seed", type=_cli.nonnegative_int, default=0)
    p.add_argument("--threads", type=_cli.positive_int, default=1)
    args = p.parse_args(argv)
    _cli.check_out(args.json.parent, "--json", args.json)
    bad = [t for t in args.tau if not 0.0 < t <= 1.0]
    if bad:
        raise _cli.UsageError(f"--tau {bad[0]}: expected a rate in (0, 1]")

    import torch

    from data.sampler import SequenceSampler
    from data.store import EpisodeStore
    from world_model.learned import diagnosis
    from world_model.learned.checkpoint import build_model, read_checkpoint
    from world_model.learned.critic import QEnsemble, frozen_copy
    from world_model.learned.networks import mlp
    from world_model.learned.training import batch_ends, batch_tensors, train_config_from_dict, value_update

    torch.set_num_threads(args.threads)
    payload = read_checkpoint(args.model)
    model, model_config, _ = build_model(payload, args.model)
    if model.q_ensemble is None:
        raise _cli.UsageError(f"--model {args.model}: the model has no Q heads (trained without --q-heads)")
    config = train_config_from_dict(payload["train_config"])
    store = EpisodeStore.open(args.model / "data")
    last = store.indices()[-5:]
    episodes = []
    for i in last:
        ep = store.load(i)
        episodes.append(diagnosis.Episode(torch.as_tensor(ep["obs"]), torch.as_tensor(ep["action"]),
                                          torch.as_tensor(ep["reward"])))  # fmt: skip
    feat, A = model.deter_size + model.stoch_size, model.action_dim
    hidden, layers = model_config.hidden, model_config.layers
    results = []
    for tau in args.tau:
        torch.manual_seed(args.seed)
        rate = dataclasses.replace(config, q_tau=tau)
        model.q_ensemble = QEnsemble(feat, A, hidden, layers, model_config.q_heads)
        model.q_target = frozen_copy(model.q_ensemble)
        model.actor_head = mlp(feat, hidden, layers, 2 * A)
        opt = torch.optim.Adam([{"params": list(model.q_ensemble.parameters())},
                                {"params": list(model.actor_head.parameters()), "lr": config.actor_lr}],
                               lr=config.lr, eps=config.eps)  # fmt: skip
        sampler = SequenceSampler(store, config.batch, config.length, seed=args.seed)
        g = torch.Generator().manual_seed(args.seed)
        curve = []
        for u in range(1, args.updates + 1):
            batch = sampler.sample()
            obs, action, reward = batch_tensors(model, batch)
            with torch.no_grad():
                x = model.preprocess(obs, g, dequantize=True)
                states = model.observe(model.encoder(x), action, embedded=True, sample=True, generator=g).states
            value_update(model, opt, states, action, reward, rate, g, batch_ends(model, batch))
            if u % args.every == 0:
                model.eval()
                row = {"updates": u, **calibrate(model, episodes, model.q_discount)}
                model.train()
                curve.append(row)
                print(f"tau {tau}: {u} updates, Q {row['value_mean']:.1f} against {row['return_mean']:.1f} "
                      f"(ratio {row['ratio']:.2f}, corr {row['corr']:.2f})", file=sys.stderr)
        results.append({"tau": tau, "curve": curve})
    import platform

    from world_model.learned import ckernels

    _cli.atomic_write_json(args.json, {
        "model": str(args.model), "episodes": last, "train_config": dataclasses.asdict(config), "results": results,
        "settings": {"updates": args.updates, "every": args.every, "seed": args.seed, "threads": args.threads,
                     "cpu": ckernels.cpu_model(), "python": platform.python_version(), "torch": torch.__version__,
                     "command": "python benchmarks/q_propagation.py " + " ".join(sys.argv[1:] if argv is None
                                                                                   else map(str, argv))},
    })  # fmt: skip
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    _cli.run_main(main)
