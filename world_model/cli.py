"""What every entry point shares: clear one-line errors, exit codes, atomic files, OUT checks.

The scripts import it first (``from world_model import cli``): it sets MuJoCo's rendering backend
before anything imports mujoco. Exit codes: 2 for usage errors (bad arguments, bad paths given on the
command line), 1 for other failures, 130 after Ctrl-C.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from data import atomic

# dm-control renders on the CPU through Mesa's EGL; choose it before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# dm-control/absl chatter (e.g. mujoco 4's "settotalmass is deprecated") would break one-line errors.
os.environ.setdefault("ABSL_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


class UsageError(Exception):
    """The user asked for something invalid: exit 2."""


class RunError(Exception):
    """Something failed that is not a usage error (bad file contents, environment): exit 1."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports bad arguments as one line (UsageError, exit 2) instead of usage + message."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


#: Longest error line printed: messages that quote a library's exception (torch's unpickler writes a
#: paragraph) are cut here rather than flooding the terminal.
MAX_MESSAGE = 600


def one_line(message: object) -> str:
    """``message`` as one line (newlines and runs of spaces collapsed), at most ``MAX_MESSAGE`` characters."""
    text = " ".join(str(message).split())
    return text if len(text) <= MAX_MESSAGE else text[: MAX_MESSAGE - 1] + "…"


def run_main(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> None:
    """Run ``main`` and turn known errors into one line on stderr with the right exit code."""
    prog = Path(sys.argv[0]).name
    try:
        code = main(argv)
    except UsageError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        _exit(2)
    except RunError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        _exit(1)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        _exit(130)
    except (RuntimeError, ImportError) as e:
        # `import mujoco` itself fails on a MUJOCO_GL it does not know (or a backend it cannot load),
        # wherever a module imports it: an environment problem, not a bug to show a traceback for.
        if "MUJOCO_GL" not in str(e):
            raise
        print(f"{prog}: error: MuJoCo cannot start with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} "
              f"({one_line(e)}); use MUJOCO_GL=egl (Mesa or a GPU), osmesa, or off when no frames are needed",
              file=sys.stderr)  # fmt: skip
        _exit(1)
    _exit(code or 0)


def _exit(code: int) -> None:
    """``sys.exit(code)``, with Ctrl-C during the interpreter's shutdown (freeing torch, joining
    threads) ending the process at once with the same code instead of a traceback or a death by
    SIGINT: the work is done and every file is closed by then."""
    import signal

    def now(signum: int, frame: object) -> None:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):  # a flush interrupted mid-write loses its text, not the exit
                stream.flush()
        os._exit(code)

    signal.signal(signal.SIGINT, now)
    # Late in its shutdown Python resets handlers it installed to the default (die by SIGINT), but
    # leaves an ignored signal ignored: from the exit handlers on, Ctrl-C is ignored.
    atexit.register(signal.signal, signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


def _number(text: str, kind: Callable[[str], Any], ok: Callable[[Any], bool], expected: str) -> Any:
    """``kind(text)`` if it parses and ``ok`` holds, else argparse's error naming ``expected`` and the input."""
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value if kind is int else text}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _number(text, int, lambda v: v >= 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _number(text, int, lambda v: v >= 0, "a non-negative integer")


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    return _number(text, float, lambda v: 0 < v < math.inf, "a positive number")


def unit_float(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    return _number(text, float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def fraction(text: str) -> float:
    """argparse type: a number strictly between 0 and 1."""
    return _number(text, float, lambda v: 0.0 < v < 1.0, "a number in (0, 1)")


def nonnegative_float(text: str) -> float:
    """argparse type: a finite float >= 0."""
    return _number(text, float, lambda v: 0 <= v < math.inf, "a number >= 0")


def one_of(*options: str) -> Callable[[str], str]:
    """argparse type: one of ``options`` (its error names them: "expected step or mean, got 'x'")."""

    def parse(text: str) -> str:
        if text not in options:
            raise argparse.ArgumentTypeError(f"expected {' or '.join(options)}, got {text!r}")
        return text

    return parse


def key_value(text: str) -> tuple[str, Any]:
    """argparse type for ``--opt KEY=VALUE``: the value as int, float, bool or string."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    value: Any = raw
    if raw.lower() in ("true", "false"):
        value = raw.lower() == "true"
    else:
        for cast in (int, float):
            try:
                value = cast(raw)
                break
            except ValueError:
                continue
    return key.replace("-", "_"), value


def opt_overrides(pairs: list[tuple[str, Any]], own_flags: dict[str, str]) -> dict[str, Any]:
    """``--opt KEY=VALUE`` pairs as optimizer options; a key that has a flag of its own (``own_flags``:
    option -> flag) is refused, naming the flag to use."""
    options = {}
    for key, value in pairs:
        if key in own_flags:
            raise UsageError(f"--opt {key}: use {own_flags[key]} instead")
        options[key] = value
    return options


# TrainConfig fields a user may set on the command line (one flag per field, same name).
TRAIN_FLAGS: tuple[tuple[str, Callable[[str], Any], str], ...] = (
    ("batch", positive_int, "sequences per batch (B)"),
    ("length", positive_int, "steps per sequence (L)"),
    ("free_nats", nonnegative_float, "KL below this is not penalized"),
    ("free_nats_mode", one_of("step", "mean"), "step: clamp each time step's KL (PlaNet's); mean: clamp the batch's "
     "mean KL (Dreamer v1/v2's)"),
    ("kl_balance", unit_float, "share of the KL gradient that trains the prior (0.5: PlaNet's plain KL)"),
    ("value_expectile", fraction, "the value head's expectile tau (0.5: the data's mean return; above 0.5: the "
     "return of the data's better behaviour)"),
    ("actor_value", one_of("imagined", "data"), "with --actor on, what the value learns: imagined (the actor's "
     "return, Dreamer's) or data (the data's return, which the actor then maximizes, as TD-MPC2's policy)"),
    ("value_rollout", nonnegative_int, "with --value on (no --actor), the value also learns on the prior states this "
     "many sampled steps out from each filtered state under the data's actions (0: filtered states only)"),
    ("value_updates", positive_int, "value updates per model update; those after the first train the value heads "
     "alone on the batch's filtered states (--q-heads, --value-heads, or --value on without --actor)"),
    ("q_tau", lambda text: _number(text, float, lambda v: 0.0 < v <= 1.0, "a rate in (0, 1]"),
     "with --q-heads, the Polyak rate of the Q target per update (TD-MPC2's 0.01)"),
    ("value_tau", lambda text: _number(text, float, lambda v: 0.0 < v <= 1.0, "a rate in (0, 1]"),
     "with --value-heads, the Polyak rate of the V target per update (default 0.01)"),
    ("compile", lambda text: one_of("on", "off")(text) == "on", "on: the update's observe loop through "
     "torch.compile (faster after a first compile of minutes; another rounding, so kept with the run; default off)"),
    ("fused", lambda text: one_of("on", "off")(text) == "on", "on: the update's observe loop with a hand-written "
     "backward, in C where kernels.c's AVX-512 build loads, its weight gradients batched over the sequence, and "
     "fused Adam (faster; another rounding, so kept with the run; default: the preset's, on for cpu-value, off "
     "with --compile on)"),
    ("bf16", lambda text: one_of("on", "off")(text) == "on", "on: with the fused update, the world model's batched "
     "matmuls in bfloat16 with float32 sums, where the CPU has AVX512_BF16 (faster; another rounding, so kept with "
     "the run; default off)"),
)


def add_train_config_args(p: argparse.ArgumentParser) -> None:
    """``--batch --length --free-nats --free-nats-mode --kl-balance --value-expectile --actor-value``: override the
    preset's TrainConfig fields;
    ``--value on|off``: its RSSMConfig's value head (``model_config_from_args``)."""
    g = p.add_argument_group("training (default: the preset's)")
    for name, kind, text in TRAIN_FLAGS:
        g.add_argument("--" + name.replace("_", "-"), type=kind, default=None, help=text,
                       metavar="{on,off}" if name in ("compile", "fused", "bf16") else None)
    g.add_argument("--value", choices=("on", "off"), default=None,
                   help="a value head, learned by TD(lambda) and added at the planning horizon's end")
    g.add_argument("--actor", choices=("on", "off"), default=None,
                   help="an actor head learned in imagination (Dreamer's); the value head (implied) then learns "
                        "the actor's return (--actor-value), and planning adds the actor's plan as a candidate")
    g.add_argument("--value-heads", type=q_heads, default=None, metavar="K",
                   help="K >= 2 two-hot V(s) heads with a slow target whose minimum over a random pair bootstraps "
                        "their TD(lambda) targets, instead of the value head (0: none)")
    g.add_argument("--q-heads", type=q_heads, default=None, metavar="K",
                   help="K >= 2 Q(s, a) heads of the actor's policy, TD-MPC2's critic (implies --actor on, instead of "
                        "the value head); planning adds gamma^H Q(s_H, pi(s_H)) and the actor's samples to every "
                        "iteration (0: none)")


def model_config_from_args(args: argparse.Namespace, config: Any, resumed_from: Path | None = None,
                           check: bool = True) -> Any:  # fmt: skip
    """The preset's RSSMConfig with ``--value`` and ``--actor`` applied (``--actor on`` implies the value head) and,
    with ``check``, the flags that need a head checked (``check_value_flags``); resuming (``resumed_from``,
    ``config`` the run's), a value other than the run's is refused."""
    value, actor = getattr(args, "value", None), getattr(args, "actor", None)
    heads = getattr(args, "q_heads", None)
    v_heads = getattr(args, "value_heads", None)
    if v_heads and (heads or actor == "on"):
        raise UsageError(f"--value-heads {v_heads} takes no actor or Q heads: drop --q-heads / --actor on")
    if v_heads and value == "on":
        raise UsageError(f"--value-heads {v_heads} replaces the value head: drop --value on")
    if heads and value == "on":
        raise UsageError(f"--q-heads {heads} replaces the value head: drop --value on")
    if heads and actor == "off":
        raise UsageError(f"--q-heads {heads} learns the actor's return: drop --actor off (--q-heads implies it)")
    if actor == "on" and value == "off" and not heads:
        raise UsageError("--actor on needs the value head: drop --value off (--actor on implies --value on)")
    if resumed_from is not None:
        for flag, given, saved in (("--value", value, "on" if config.value else "off"),
                                   ("--actor", actor, "on" if config.actor else "off"),
                                   ("--q-heads", heads, config.q_heads),
                                   ("--value-heads", v_heads, config.value_heads)):  # fmt: skip
            if given is not None:
                refuse_changed(flag, given, saved, resumed_from)
        return config  # the training flags must match the run's (train_config_from_args), checked when it began
    if v_heads:  # replaces the preset's value head
        config = dataclasses.replace(config, value_heads=v_heads, value=False)
    elif v_heads == 0:
        config = dataclasses.replace(config, value_heads=0)
    if heads:
        config = dataclasses.replace(config, q_heads=heads, actor=True, value=False)
    elif heads == 0:
        config = dataclasses.replace(config, q_heads=0)
    if value is not None:
        config = dataclasses.replace(config, value=value == "on")
    if actor is not None and not heads:
        config = dataclasses.replace(config, actor=actor == "on", value=config.value or actor == "on")
    if check:
        check_value_flags(args, config)
    return config


def q_heads(text: str) -> int:
    """argparse type for ``--q-heads``: 0 or an integer >= 2."""
    return _number(text, int, lambda k: k == 0 or k >= 2, "0 or an integer >= 2")


def check_value_flags(args: argparse.Namespace, config: Any) -> None:
    """``--actor-value`` needs the actor head; ``--value-expectile`` shapes the data's value: refused without a value
    head, or with an actor head whose value learns the actor's imagined return."""
    if getattr(args, "compile", None) and getattr(args, "fused", None):
        raise UsageError("--compile on and --fused on are two ways to run the observe loop: choose one")
    rollout = getattr(args, "value_rollout", None)
    if rollout and not (config.value and not config.actor):
        raise UsageError(f"--value-rollout {rollout} applies to the value head without an actor: add --value on "
                         "(and drop --actor on)")
    if getattr(args, "q_tau", None) is not None and not config.q_heads:
        raise UsageError(f"--q-tau {args.q_tau} applies to Q heads: add --q-heads K")
    updates = getattr(args, "value_updates", None)
    if updates is not None and updates > 1 and not (config.q_heads or config.value_heads or
                                                    (config.value and not config.actor)):  # fmt: skip
        raise UsageError(f"--value-updates {updates} needs value heads that learn apart from the model: add --q-heads "
                         "K, --value-heads K, or --value on without --actor on")
    if getattr(args, "value_tau", None) is not None and not config.value_heads:
        raise UsageError(f"--value-tau {args.value_tau} applies to V heads: add --value-heads K")
    given = getattr(args, "actor_value", None)
    if given is not None and not config.actor:
        raise UsageError(f"--actor-value {given} needs the actor head: add --actor on")
    tau = getattr(args, "value_expectile", None)
    if tau is None or tau == 0.5:
        return
    if not (config.value or config.value_heads):
        raise UsageError(f"--value-expectile {tau} needs the value head: add --value on")
    if config.actor and given != "data":
        raise UsageError(f"--value-expectile {tau}: the actor head's value learns the actor's imagined return; "
                         "add --actor-value data (or drop --value-expectile)")


def train_config_from_args(args: argparse.Namespace, config: Any, resumed_from: Path | None = None) -> Any:
    """``config`` with the given flags applied; resuming (``resumed_from``), a flag that differs is refused."""
    given = {name: getattr(args, name) for name, _, _ in TRAIN_FLAGS if getattr(args, name) is not None}
    if resumed_from is not None:
        for name, value in given.items():
            refuse_changed("--" + name.replace("_", "-"), value, getattr(config, name), resumed_from)
        return config
    if given.get("compile") and "fused" not in given:
        given["fused"] = False  # the two exclude each other: --compile on takes the loop from a fused preset
    config = dataclasses.replace(config, **given)
    if getattr(config, "bf16", False):
        check_bf16(config)
    rollout = getattr(config, "value_rollout", 0)
    if rollout and not 0 < rollout < config.length - 1:
        raise UsageError(f"--value-rollout {rollout}: sequences of --length {config.length} allow 1 to "
                         f"{config.length - 2}")
    return config


def check_bf16(config: Any) -> None:
    """``--bf16 on`` runs in the fused update, on a CPU whose bfloat16 dot products are native (AVX512_BF16):
    elsewhere torch emulates them, slower than float32."""
    if not config.fused:
        raise UsageError("--bf16 on runs in the fused update: add --fused on (or drop --compile on)")
    from world_model.learned.ckernels import simd_flags

    if "avx512_bf16" not in simd_flags():
        raise UsageError(f"--bf16 on needs a CPU with AVX512_BF16; this one has {' '.join(simd_flags()) or 'none'}")


def check_plan_bf16(flag: str = "--plan-bf16 on") -> None:
    """Planning in bfloat16 runs in kernels.c's ``rssm_imagine_bf16``, built where the CPU has AVX512_BF16."""
    from world_model.learned import ckernels

    lib = ckernels.load()
    if lib is None:
        raise UsageError(f"{flag} runs in the C kernels, which are not available here: {ckernels.why_not()}")
    if not lib.rssm_has_bf16():
        raise UsageError(f"{flag} needs a CPU with AVX512_BF16; this one has "
                         f"{' '.join(ckernels.simd_flags()) or 'none'}")  # fmt: skip


def refuse_changed(flag: str, given: object, saved: object, run: Path) -> None:
    """Resuming the run in ``run``: a ``flag`` given with another value than the run's is a usage error."""
    if given is not None and given != saved:
        raise UsageError(f"{flag} {given} differs from the run in {run} ({saved}); drop it to resume")


# The one atomic writer (data/atomic.py), under the names the scripts use.
atomic_write_bytes, atomic_write_text, atomic_write_json = atomic.write_bytes, atomic.write_text, atomic.write_json


def prepare_out(out: Path, *, resume: bool = False, markers: tuple[str, ...] = ()) -> Path:
    """Make ``out`` ready: refuse one holding a run (any of ``markers``) unless resuming; check writable."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    held = [m for m in markers if (out / m).exists()]
    if held and not resume:
        raise UsageError(f"--out {out} already holds a run ({held[0]}); pass --resume or choose a new folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as e:
        raise UsageError(f"--out {out} is not writable ({e.strerror})") from None
    return out


#: Written by train-agent, run-mpc and policy-search as their last act: a run folder holding it is a
#: finished run (the sweep skips it). Its ``return`` is the run's headline figure.
COMPLETE = "complete.json"


def mark_complete(out: Path, job: str, final_return: float | None, **fields: Any) -> None:
    """Mark the run in ``out`` finished (atomically; the last file a job writes)."""
    atomic.write_json(Path(out) / COMPLETE, {"job": job, "return": final_return, **fields})


def unmark_complete(out: Path) -> None:
    """A job about to (re)do work in ``out`` first removes a stale mark (say, train-agent resumed to more steps)."""
    (Path(out) / COMPLETE).unlink(missing_ok=True)


def check_out(out: Path | None, flag: str = "--out", given: Path | None = None) -> None:
    """Refuse an ``--out`` folder that can never be created or written, before any slow setup; creates nothing.

    ``prepare_out`` (which creates the folder) still runs once every input is checked; this only makes
    the plain mistakes (a file, a path under a file, a read-only place) fail at once. For a file's folder
    (``--video``, ``--json``) ``flag`` names the option and ``given`` the file the user typed.
    """
    if out is None:
        return
    out = Path(out)
    named = f"{flag} {out}" if given is None else f"{flag} {given} (its folder {out})"
    if out.exists() and not out.is_dir():
        raise UsageError(f"{named} exists and is not a folder")
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{named} is not writable (Not a directory: {existing} is a file)")
    if not os.access(existing, os.W_OK):
        raise UsageError(f"{named} is not writable (Permission denied on {existing})")


def check_planning_args(args: argparse.Namespace, kind: str) -> Path:
    """run-mpc's and policy-search's first checks, before torch is imported: ``--model`` ('sim' or an existing
    folder), ``--out`` and ``--task``. Returns OUT, by default ``runs/KIND-TASK-OPTIMIZER-TIME``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"{kind}-{args.task or 'model'}-{args.optimizer}-{stamp}"
    if args.model != "sim" and not Path(args.model).exists():
        raise UsageError(f"--model {args.model}: no such folder; give 'sim' or a train-model OUT folder")
    check_out(out)
    check_task(args.task)
    return out


def check_task(task: str | None) -> None:
    """Refuse an unknown ``--task`` before torch is imported (seconds) or an environment is built."""
    if task is None:
        return
    from data.envs import default_action_repeat

    with env_errors():  # dm_control's import sets up the GL backend: RenderError is possible here too
        default_action_repeat(task)


def seed_globals(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators: checkpoints capture all three, so an
    unseeded one would make two identical runs write different files (and a library drawing from
    one would make them differ for real)."""
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def dataset_error(e: Exception, root: Path, flag: str = "--data") -> UsageError | RunError:
    """Sort a ``data.store.DatasetError`` about the folder ``root`` the user named with ``flag``.

    A folder that is not a dataset at all (missing, a file, empty, no or an unreadable meta.json) is a
    usage error; a dataset whose episode files are damaged (truncated, tampered, a foreign file named
    like an episode) is a run error: the command was right, the data is not.
    """
    from data.store import META_FILE, DatasetMeta

    try:
        DatasetMeta.from_json((Path(root) / META_FILE).read_text())
    except Exception:
        return UsageError(f"{flag}: {e}")
    return RunError(f"{flag}: {e}")


def checkpoint_error(e: Exception, path: Path | str, flag: str = "--model") -> UsageError | RunError:
    """Sort a ``world_model.learned.checkpoint.CheckpointError`` for the checkpoint the user named with ``flag``.

    No checkpoint there, another kind of file, or a model for another task or observation shape is a
    usage error; a checkpoint file that is there but cannot be read (truncated, corrupt) is a run error.
    """
    from world_model.learned.checkpoint import checkpoint_path

    damaged = checkpoint_path(path).is_file() and any(
        s in str(e) for s in ("unreadable or corrupt", "does not describe a valid RSSM", "has no valid spec")
    )
    return (RunError if damaged else UsageError)(f"{flag}: {e}")


class StopFlag:
    """SIGINT handling for long loops: the first Ctrl-C asks the loop to stop at a safe point (it
    saves what it has), a second one interrupts at once."""

    def __init__(self) -> None:
        self.set = False
        self._old: Any = None

    def __enter__(self) -> StopFlag:
        import signal

        self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        signal.signal(signal.SIGINT, self._old)

    def _handle(self, signum: int, frame: object) -> None:
        if self.set:
            raise KeyboardInterrupt
        self.set = True

    def __call__(self) -> bool:
        return self.set


def mean_stderr(values: list[float]) -> tuple[float, float | None]:
    """Mean and standard error σ/√m of ``values`` (σ the sample standard deviation; None for one value)."""
    m = len(values)
    mean = sum(values) / m
    if m < 2:
        return mean, None
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (m - 1) / m)


def episode_summary(returns: list[float]) -> dict[str, float | None]:
    """``{"mean", "stderr"}`` of per-episode returns, as results.json holds them."""
    mean, stderr = mean_stderr([float(r) for r in returns])
    return {"mean": mean, "stderr": stderr}


def build_env(task: str, **kwargs: Any) -> Any:
    """``data.envs.make_env(task, **kwargs)`` with its errors as the scripts report them: an unknown
    task or bad option is a usage error (exit 2), no renderer is a run error (exit 1)."""
    from data.envs import make_env

    with env_errors():
        return make_env(task, **kwargs)


@contextlib.contextmanager
def env_errors() -> Iterator[None]:
    """Map ``data.envs`` errors as the scripts report them: an unknown task or a bad option is a usage
    error (exit 2), no renderer or no Gymnasium (the gym extra) a run error (exit 1)."""
    from data.envs import RenderError, UnknownTaskError
    from data.gym_envs import MissingExtraError

    try:
        yield
    except UnknownTaskError as e:
        raise UsageError(f"--task: {e}") from None
    except (RenderError, MissingExtraError) as e:
        raise RunError(str(e)) from None
    except ValueError as e:
        raise UsageError(str(e)) from None


# run-mpc's and policy-search's shared start: what world the flags name, checked, loaded and built.


def check_model_flags(model: str, task: str | None, action_repeat: int | None) -> None:
    """``--model sim`` needs ``--task``; a trained model fixes its action repeat, so ``--action-repeat`` is sim's."""
    if model == "sim" and task is None:
        raise UsageError("--task is required with --model sim")
    if model != "sim" and action_repeat is not None:
        raise UsageError("--action-repeat applies to --model sim only; a trained model fixes its repeat")


def load_planning_model(model: str, device: str = "cpu") -> tuple[Any, Any, dict[str, Any]]:
    """``--model``: the trained RSSM (eval mode, on ``device``), its TaskSpec and its checkpoint's ``extra`` (the run's
    preset, planning budget and dataset), or ``(None, None, {})`` for 'sim'. A missing or damaged checkpoint is
    refused as ``checkpoint_error`` sorts it; ``--device cuda`` where there is no CUDA device is a usage error."""
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here; use --device cpu")
    if model == "sim":
        return None, None, {}
    from world_model.learned.checkpoint import CheckpointError, load_run

    try:
        return load_run(model, device=device)
    except CheckpointError as e:
        raise checkpoint_error(e, model) from None


def planning_env(task: str | None, spec: Any, model: str, *, seed: int, episode_steps: int | None,
                 action_repeat: int | None = None) -> Any:  # fmt: skip
    """The real environment of ``task`` (None: the trained model's). With a model's ``spec`` (None for sim) it has
    the model's action repeat and observation kind, and one whose task or observations differ from what the model
    (``--model model``) was trained on is refused; sim takes ``action_repeat`` (None: the task's default)."""
    repeat = spec.action_repeat if spec is not None else action_repeat
    env = build_env(task if task is not None else spec.task, seed=seed, action_repeat=repeat,
                    pixels=spec is not None and spec.obs_kind == "pixels", episode_steps=episode_steps)  # fmt: skip
    if spec is not None and (spec.task != env.task or tuple(spec.obs_shape) != tuple(env.obs_shape)):
        raise UsageError(f"--model {model} was trained on {spec.task} with observations {list(spec.obs_shape)}, "
                         f"but --task {env.task} gives {list(env.obs_shape)}")  # fmt: skip
    return env


def planning_results(env: Any, optimizer: str, settings: dict[str, Any], model: str, seed: int,
                     episode_steps: int) -> dict[str, Any]:  # fmt: skip
    """results.json's keys that run-mpc and policy-search share, before the first episode (each adds its own)."""
    return {
        "task": env.task, "optimizer": optimizer, "settings": settings, "model": model, "seed": seed,
        "action_repeat": env.action_repeat, "episode_steps": episode_steps,
        "returns": [], "mean": None, "stderr": None, "env_steps": 0, "decisions": 0, "ms_per_decision": None,
    }  # fmt: skip
