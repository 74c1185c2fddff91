"""Train the PlaNet-style RSSM world model on a dataset folder (see world_model/learned/training.py).

    python scripts/train_model.py --data data/cartpole --out runs/model --steps 5000
    python scripts/train_model.py --data data/cartpole --out runs/model --steps 8000 --resume

--steps is the total to reach: --resume continues a stopped run from OUT/latest.pt (and drops
metrics written after it) and ends exactly where an uninterrupted run with the same seed would
(bit-identical on the CPU). The last --val-fraction of the episodes (at least one) are held out;
every --eval-every steps one JSON line goes to OUT/metrics.jsonl: step, the training losses, and
validation val_obs_mse, val_reward_mse (one step, from posterior states), val_reward_mse_openloop
(the last 12 rewards of each sequence predicted open loop) and val_reward_mse_const(_openloop)
(the mean training reward as the prediction: the baseline). Ctrl-C saves a checkpoint and stops.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from world_model import cli as _cli  # first: sets MUJOCO_GL before mujoco is imported
from world_model import recording as _recording
from world_model.cli import (
    ArgumentParser,
    RunError,
    StopFlag,
    UsageError,
    nonnegative_int,
    positive_int,
    prepare_out,
)
from world_model.presets import PRESET_NAMES

METRICS = "metrics.jsonl"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset folder (collect_data.py's --out)")
    p.add_argument("--out", required=True, type=Path, help="run folder: latest.pt, metrics.jsonl")
    p.add_argument("--steps", required=True, type=positive_int, help="total updates to reach")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--preset", choices=PRESET_NAMES, default=None, help="model and batch sizes (default cpu; tiny for smoke runs)"
    )
    p.add_argument("--seed", type=nonnegative_int, default=None, help="seed (default 0)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to train (default cpu)")
    p.add_argument("--eval-every", type=positive_int, default=500, help="steps between validations (default 500)")
    p.add_argument(
        "--checkpoint-every", type=positive_int, default=1000, help="steps between checkpoints (default 1000)"
    )
    _cli.add_train_config_args(p)
    p.add_argument("--val-fraction", type=_cli.fraction, default=0.1, help="episodes held out, last ones (default 0.1)")
    p.add_argument("--val-batches", type=positive_int, default=4, help="fixed validation batches (default 4)")
    p.add_argument(
        "--threads",
        type=nonnegative_int,
        default=1,
        help="torch intra-op threads (default 1: on shared CPU cores two contending threads made these small "
        "recurrent updates 3-20x slower; 0: torch's choice)",
    )
    p.add_argument(
        "--on-nonfinite",
        choices=("stop", "skip"),
        default=None,
        help="a batch whose loss or gradient is NaN/inf: stop, keeping the last good checkpoint (default), "
        "or skip it and count it (metrics' 'skipped')",
    )
    _recording.add_rerun_args(p)
    return p.parse_args(argv)


def open_store(path: Path) -> Any:
    """The dataset at ``path``, or a UsageError saying what is wrong with it."""
    from data.store import DatasetError, EpisodeStore

    if not path.exists():
        raise UsageError(f"--data {path} does not exist")
    if not path.is_dir():
        raise UsageError(f"--data {path} is a file, expected a dataset folder")
    try:
        store = EpisodeStore.open(path)
    except DatasetError as e:
        raise _cli.dataset_error(e, path) from None
    if store.num_episodes < 2:
        raise UsageError(
            f"--data {path} holds {store.num_episodes} episode(s); training needs at least 2 (one is held out)"
        )
    return store


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _cli.check_out(args.out)
    store = open_store(args.data)
    if not (args.resume and (Path(args.out) / "latest.pt").exists()):  # a new run's flag conflicts before OUT is made
        from world_model.presets import PRESETS

        _cli.model_config_from_args(args, PRESETS[args.preset or "cpu"].model)
        _cli.train_config_from_args(args, PRESETS[args.preset or "cpu"].train)
    out = prepare_out(args.out, resume=args.resume, markers=("latest.pt", METRICS))
    from data.store import DatasetError

    try:
        return train_model(args, store, out)
    except DatasetError as e:  # an episode that is corrupt inside, found when it is first read
        raise RunError(str(e)) from None


def train_model(args: argparse.Namespace, store: Any, out: Path) -> int:
    """Everything after the arguments and folders are checked: the flags into a ``FitState`` (new, or the run in
    OUT, whose settings a flag may not change) and ``world_model.learned.fit.fit``."""
    import torch
    from tqdm import tqdm

    from world_model.learned.checkpoint import CheckpointError, check_spec, read_checkpoint, spec_of
    from world_model.learned.fit import RUN_KEYS, FitConfig, FitState, fit
    from world_model.learned.training import NonFiniteLossError
    from world_model.presets import PRESETS

    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; use --device cpu")
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)  # small recurrent nets on shared cores: 1 often beats contending
    spec = store.meta.spec
    ckpt = out / "latest.pt"
    payload = None
    if args.resume and ckpt.exists():
        try:
            payload = read_checkpoint(ckpt)
            saved_spec = spec_of(payload, ckpt)
        except CheckpointError as e:
            raise RunError(str(e)) from None
        try:
            check_spec(saved_spec, ckpt, spec.task, spec.obs_shape)
        except CheckpointError as e:
            raise UsageError(f"--data {args.data} does not fit the run in {out}: {e}") from None
    schedule = FitConfig(args.steps, args.eval_every, args.checkpoint_every, args.val_fraction, args.val_batches,
                         0 if args.seed is None else args.seed)  # fmt: skip
    if payload is None:
        preset = args.preset or "cpu"
        config = _cli.train_config_from_args(args, PRESETS[preset].train)
        model_config = _cli.model_config_from_args(args, PRESETS[preset].model)
        state = FitState.new(store, model_config, config, schedule, device)
    else:
        extra = payload["extra"]
        lacking = [k for k in RUN_KEYS if k not in extra]
        if lacking:  # e.g. train_agent's checkpoint: a model, but not a train_model run to continue
            raise UsageError(f"--out {out}: latest.pt was not written by train_model (it lacks {', '.join(lacking)}); "
                             "train into a new --out")
        preset = extra["preset"]
        _cli.refuse_changed("--preset", args.preset, preset, out)
        _cli.refuse_changed("--seed", args.seed, extra["seed"], out)
        if extra["device"] != args.device:
            raise UsageError(f"--device {args.device}: the run in {out} trained on {extra['device']}; resume there")
        missing = sorted(set(extra["train_episodes"] + extra["val_episodes"]) - set(store.indices()))
        if missing:
            raise UsageError(f"--data {args.data} lacks episodes {missing[:5]} the run in {out} was trained on")
        state = FitState.resumed(payload, ckpt, device,
                                 lambda c: _cli.train_config_from_args(args, c, resumed_from=out))  # fmt: skip
        _cli.model_config_from_args(args, state.run.model_config, resumed_from=out)
        del payload
    if args.on_nonfinite is not None:  # how to react, not what is learned: a resumed run may change it
        state.run.config = dataclasses.replace(state.run.config, on_nonfinite=args.on_nonfinite)
    config = state.run.config
    H = config.openloop_horizon
    if config.length <= H:
        raise UsageError(f"--length {config.length} (preset {preset}): sequences must be longer than the {H} "
                         f"open-loop validation steps; give at least {H + 1}")
    start = state.step
    if start >= args.steps:
        print(f"{out} is already at step {start} >= --steps {args.steps}; nothing to do")
        return 0
    last_metrics: dict[str, Any] = {}

    def on_metrics(step: int, record: dict[str, Any]) -> None:
        rec.log_train(step, {k: float(v) for k, v in record.items() if k != "step"})
        last_metrics.update(record)
        bar.write(
            f"step {step}: loss {record['loss']:.3f}  val_obs_mse {record['val_obs_mse']:.4f}  "
            f"val_reward_mse {record['val_reward_mse']:.4f} (openloop {record['val_reward_mse_openloop']:.4f}, "
            f"const {record['val_reward_mse_const']:.4f})"
        )

    t0 = [time.perf_counter(), start]

    def on_step(step: int, values: dict[str, float]) -> None:
        bar.update(1)
        if step % 10 == 0 or step == args.steps:
            rec.log_train(step, {"loss": values["loss"], "kl": values["kl"]})
            now = time.perf_counter()
            sps = (step - t0[1]) / max(now - t0[0], 1e-9)
            bar.set_postfix(
                loss=f"{values['loss']:.2f}", obs=f"{values['obs_nll']:.2f}", rew=f"{values['reward_nll']:.3f}",
                kl=f"{values['kl']:.2f}", sps=f"{sps:.1f}",
            )  # fmt: skip
            t0[:] = [now, step]

    rec = _recording.recording_from_args(args, out, "train_model", layout="train")
    with rec, StopFlag() as stop, tqdm(total=args.steps, initial=start, unit="step", dynamic_ncols=True) as bar:
        try:
            result = fit(store, out, state, schedule, preset=preset, device=device, data=str(args.data),
                         should_stop=stop, on_metrics=on_metrics, on_step=on_step)  # fmt: skip
        except ValueError as e:
            raise UsageError(f"--data {args.data}: {e}") from None
        except NonFiniteLossError as e:
            kept = (f"kept the last good checkpoint {ckpt} (step {read_checkpoint(ckpt)['step']})" if ckpt.exists()
                    else "no checkpoint had been written yet")  # fmt: skip
            raise RunError(f"{e}; stopped, {kept}; check the data for absurd values, or resume with "
                           f"--on-nonfinite skip") from None
    if result.stopped:
        print(f"interrupted at step {result.step}; checkpoint {ckpt}; continue with --resume", flush=True)
        return 130
    if last_metrics:
        m = last_metrics
        print(
            f"trained to step {result.step}: val_reward_mse {m['val_reward_mse']:.4f}, openloop "
            f"{m['val_reward_mse_openloop']:.4f} (constant baseline {m['val_reward_mse_const']:.4f}, "
            f"{m['val_reward_mse_const_openloop']:.4f}); checkpoint {ckpt}"
        )
    return 0
