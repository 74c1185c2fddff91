"""Rerun recordings of runs: the one module in the project that imports rerun.

Scripts call ``add_rerun_args(parser)`` and ``open_recording(...)``; with ``--rerun off`` they get a
``Recorder`` whose methods do nothing and rerun is never imported (the import happens inside
``RerunRecorder``). A recording has three timelines on its planning data:

* ``decision`` — agent steps (cumulative over the run's episodes),
* ``env_step`` — environment steps (decisions × action repeat), the one to compare runs by,
* ``plan_iter`` — optimizer iterations counted over the whole run (it never restarts),

plus ``model_step`` for training, and ``race_iter`` / ``evaluations`` for the race. Every planning
entity carries all three planning timelines, so each view works whichever one the time panel shows.

Entities: ``env/camera|action|reward|return``; ``plan/returns`` (best, elite mean, worst elite and
mean per iteration), ``plan/first`` (the first planned action's distribution per iteration),
``plan/state/<scalar>``, ``plan/candidates`` (sorted returns, at most 128 bars),
``plan/params`` (policy parameters' distribution, for flat candidates),
``plan/horizon/<stat>`` (the distribution over the horizon); ``imagined/rewards`` (predicted reward
per horizon step of the top candidates), ``imagined/executed_reward``, ``imagined/frames``;
``train/<metric>``; ``race/<terrain>/map/...`` and ``race/<terrain>/best/<optimizer>``.

Subsampling: scalars every decision and iteration; camera frames, candidate bar charts, horizon
plots and imagined rollouts every ``every``-th decision (``heavy(decision)``), and only while the
time spent in the recorder stays within ``budget`` (default 4%) of the planning time it has seen,
so a cheap planner is not slowed down by a fixed rate; rerun's own threads add about a third more.

Horizon plots are 2-D spatial views, whose y axis points down: values are drawn negated so that up
means larger, x spans the horizon from 0 to 2 and imagined rewards are scaled to the range printed
on the plot.

The .rrd is streamed as it is written (the viewer can follow it live), so it is not written to a
temp file and renamed; ``close()`` (or Ctrl-C, or SIGTERM, which this module turns into SystemExit
while a recording is open) writes the footer. After SIGKILL the file keeps everything up to the
last flush (at most ~0.2 s lost) but has no footer: the viewer still opens it, and
``rerun rrd optimize IN.rrd -o OUT.rrd`` rewrites it with one.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.search import Callback
from world_model.cli import RunError, UsageError, atomic_write_bytes, positive_float, positive_int

if TYPE_CHECKING:
    from world_model.toy.race import RaceCallback

MAGIC = b"RRF2"
FOOTER = b"RRF2FOOT"
#: Where Vulkan loaders look for drivers (ICD manifests); lavapipe installs ``lvp_icd.*.json``.
ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")

MODES = ("save", "spawn", "off")
LAYOUTS = ("mpc", "train", "agent", "race")
RECORDING = "recording.rrd"
#: Camera frames and full imagined/candidate detail every 50th decision. Measured on real run-mpc
#: runs (learned cartpole model, cpu planner, ~100-150 ms per decision, interleaved runs on the busy
#: 2-core machine): every 10th decision cost +13% plan time (145.7 vs 165.1 ms), every 50th was
#: within the noise; ~1.6 MB per 1000 decisions at every 10th.
DEFAULT_EVERY = 50
#: Imagined rollouts drawn per heavy decision (the best candidates of the last iteration).
DEFAULT_TOP = 16
#: Heavy decisions are skipped while the recorder's own time exceeds this fraction of plan time.
DEFAULT_BUDGET = 0.04

_PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]  # fmt: skip
_WIDTH = 2.0  # horizon plots span x in [0, 2]
_FLUSH_ROWS = 512  # buffered scalar rows are sent when this many are pending ...
_FLUSH_SECONDS = 1.0  # ... or this long after the last send (a live viewer lags at most this much)
_BARS = 128  # sorted returns are drawn as at most this many bars (evenly spaced ranks, best and worst kept)
_COVARIANCE = re.compile(r"(c|cov|covariance|.*_cov|.*_covariance)", re.IGNORECASE)


def add_rerun_args(parser: argparse.ArgumentParser, default: str = "save") -> None:
    """Add ``--rerun save|spawn|off``, ``--rerun-every K``, ``--rerun-top M`` and ``--rerun-budget F``."""
    g = parser.add_argument_group("recording (rerun)")
    g.add_argument("--rerun", choices=MODES, default=default,
                   help=f"save OUT/{RECORDING}, stream to a spawned viewer, or record nothing (default {default})")
    g.add_argument("--rerun-every", type=positive_int, default=DEFAULT_EVERY, metavar="K",
                   help="camera frames, candidate returns and imagined rollouts every K-th decision; "
                        f"scalars always (default {DEFAULT_EVERY})")
    g.add_argument("--rerun-top", type=positive_int, default=DEFAULT_TOP, metavar="M",
                   help=f"imagined rollouts drawn for the M best candidates (default {DEFAULT_TOP})")
    g.add_argument("--rerun-budget", type=positive_float, default=DEFAULT_BUDGET, metavar="F",
                   help="skip heavy decisions while logging takes more than this fraction of planning time "
                        f"(default {DEFAULT_BUDGET}; 1e9 never skips)")  # fmt: skip


def recording_from_args(args: argparse.Namespace, out: Path, app: str, layout: str = "mpc") -> Recorder:
    """``open_recording`` with the options ``add_rerun_args`` parsed."""
    return open_recording(args.rerun, out, app, layout, every=args.rerun_every, top=args.rerun_top,
                          budget=args.rerun_budget)


def open_recording(
    mode: str,
    out: Path | None,
    app: str,
    layout: str = "mpc",
    *,
    every: int = DEFAULT_EVERY,
    top: int = DEFAULT_TOP,
    budget: float | None = None,
    recording_id: str | None = None,
) -> Recorder:
    """A recorder for one run: ``save`` streams to ``out/recording.rrd`` (``recording-2.rrd``, ... if
    taken, so a resumed run never clobbers one), ``spawn`` streams to a new viewer, ``off`` records
    nothing and never imports rerun. ``layout`` picks the default blueprint (one of ``LAYOUTS``).
    ``budget`` (a fraction; None: no limit, every ``every``-th decision is heavy) caps the recorder's
    time relative to planning time; the CLI passes ``DEFAULT_BUDGET``.
    """
    if mode not in MODES:
        raise ValueError(f"rerun mode must be one of {', '.join(MODES)}, got {mode!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if every < 1 or top < 1 or (budget is not None and not budget > 0):
        raise ValueError(f"every and top must be >= 1 and budget > 0, got every={every}, top={top}, budget={budget}")
    if mode == "off":
        return RaceRecorder(every, top) if layout == "race" else Recorder(every, top)
    path = None
    if mode == "save":
        if out is None:
            raise ValueError("--rerun save needs an output folder")
        Path(out).mkdir(parents=True, exist_ok=True)
        path = free_path(Path(out))
    cls = RerunRaceRecorder if layout == "race" else RerunRecorder
    return cls(app, layout, path, every, top, budget, recording_id or str(uuid.uuid4()))


def open_race_recording(mode: str, out: Path | None, app: str, *, every: int = DEFAULT_EVERY,
                        top: int = DEFAULT_TOP) -> RaceRecorder:
    """``open_recording`` with the race's layout, typed as the recorder that has the race's methods."""
    rec = open_recording(mode, out, app, "race", every=every, top=top)
    assert isinstance(rec, RaceRecorder), f"layout race gives a RaceRecorder, got {type(rec).__name__}"
    return rec


def free_path(out: Path) -> Path:
    """``out/recording.rrd``, or the first free ``out/recording-<n>.rrd``."""
    path, n = out / RECORDING, 2
    while path.exists():
        path, n = out / f"recording-{n}.rrd", n + 1
    return path


class Recorder:
    """Records nothing (``--rerun off``); ``RerunRecorder`` does the logging with the same methods.

    Every ``log_*`` takes plain numbers, numpy arrays or torch tensors (any device).
    """

    enabled = False

    def __init__(self, every: int = DEFAULT_EVERY, top: int = DEFAULT_TOP) -> None:
        self.every = int(every)
        self.top = int(top)
        self.path: Path | None = None

    def heavy(self, decision: int) -> bool:
        """Whether ``decision`` gets full detail (frames, bar charts, imagined rollouts); never when off."""
        return False

    def plan_callback(self, decision: int, env_step: int, elites: int | None = None) -> Callback | None:
        """The per-iteration callback for this decision's search (None when off: no overhead at all).

        ``elites`` is the optimizer's K (default: the best 10%). With several environments planned
        together (candidates ``[E, N, H, A]``) environment 0 is logged.
        """
        return None

    def top_candidates(self) -> Any | None:
        """The best ``top`` candidates ``[M, *shape]`` of the last iteration, if that decision was heavy."""
        return None

    def log_env(self, decision: int, env_step: int, *, action: Any = None, reward: float | None = None,
                episode_return: float | None = None, frame: Any = None) -> None:
        """The real step: executed ``action [A]``, ``reward``, running ``episode_return``; ``frame`` (an
        image ``[h, w, 3]``/``[3, h, w]`` or a callable returning one, called only on heavy decisions)."""

    def log_predicted(self, decision: int, env_step: int, reward: float) -> None:
        """The executed plan's predicted reward for this decision, drawn beside the real one (once per
        decision; ``log_imagined`` with the executed plan logs it on heavy decisions)."""

    def log_executed_prediction(self, decision: int, env_step: int, rollout: Callable[[Any], Any], plan: Any) -> None:
        """Every decision: the executed plan's predicted first reward, from ``rollout(plan[None])`` (an
        evaluator's rollout method, run only when recording; one candidate, so cheap), unless
        ``log_imagined`` logged it already for this decision."""

    def log_fallback(self, decision: int, env_step: int) -> None:
        """Mark a decision where no candidate had a finite return (the previous plan, shifted, was executed)."""

    def log_imagined(self, decision: int, env_step: int, rollout: Any, executed: Any = None, plan: Any = None) -> None:
        """Imagined rollouts, heavy decisions only: ``rollout`` is a ``planner.Rollout`` of candidates
        (rewards ``[M, H]``; states as frames for pixel models) with ``executed`` the executed plan's
        (``[1, H]``, highlighted), or an evaluator's ``rollout`` method, which is then run here on
        ``top_candidates()`` and ``plan [*shape]`` in one batch (and its time counted in the budget)."""

    def log_train(self, step: int, metrics: Mapping[str, float], env_step: int | None = None) -> None:
        """Training metrics (``loss``, ``val/...``) at model update ``step``."""

    def log_eval(self, env_step: int, episode_return: float, name: str = "eval_return") -> None:
        """An evaluation (or collected) episode's return against environment steps."""

    def log_text(self, text: str) -> None:
        """A line in the recording's log."""

    def flush(self) -> None:
        """Push everything logged so far to the file or viewer."""

    def close(self) -> None:
        """Flush and finish the recording (writes the .rrd footer)."""

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RaceRecorder(Recorder):
    """A recorder for the policy-search race (``layout="race"``): adds terrains and populations on them."""

    def log_terrain(self, name: str, image: Any, low: float, high: float,
                    optimum: tuple[float, float] | None = None) -> None:
        """A race terrain: ``image[i, j] = f(x=axis[j], y=axis[i])`` on ``linspace(low, high)`` (row 0 = low)."""

    def race_callback(self, seeds: int = 1) -> RaceCallback | None:
        """scripts/race.py's callback: populations as points on their terrain (seeds below ``seeds``)."""
        return None


def _charged(method: Callable[..., None]) -> Callable[..., None]:
    """Count the time spent in ``method`` against the logging budget."""

    @functools.wraps(method)
    def timed(self: RerunRecorder, *args: Any, **kwargs: Any) -> None:
        start = time.perf_counter()
        try:
            method(self, *args, **kwargs)
        finally:
            self.spent += time.perf_counter() - start

    return timed


class RerunRecorder(Recorder):
    """Logs to one ``rr.RecordingStream`` (per run, so tests and several runs per process stay apart)."""

    enabled = True

    def __init__(self, app: str, layout: str, path: Path | None, every: int, top: int, budget: float | None,
                 recording_id: str) -> None:
        super().__init__(every, top)
        self.budget = budget
        self.spent = 0.0  # seconds spent in the recorder's planning-time methods
        self.planned = 0.0  # seconds of planning seen between plan callbacks
        self._mark = 0.0
        self._decided = (-1, False)
        self._predicted = -1
        self._now: dict[str, int] = {}
        self._applied = False
        self._pending: dict[tuple[str, tuple[str, ...], int], tuple[dict[str, list[int]], list[np.ndarray]]] = {}
        self._pending_rows = 0
        self._sent = time.perf_counter()
        import rerun as rr  # the only place rerun is imported

        self._rr = rr
        self.layout = layout
        self.path = path
        self.recording_id = recording_id
        self._rec = rr.RecordingStream(app, recording_id=recording_id)
        self._plan_iter = 0
        self._styled: set[str] = set()
        self._groups: set[str] = set()  # optional views seen so far (the blueprint grows with them)
        self._metrics: list[str] = []
        self._terrains: dict[str, tuple[float, float, int]] = {}
        self._top: Any = None
        self._closed = False
        self._old_term: Any = None
        try:
            if path is not None:
                self._rec.save(path, default_blueprint=self._blueprint())
            else:
                self._rec.spawn(default_blueprint=self._blueprint())
        except Exception as e:  # rerun's errors (no viewer binary, unwritable file) become one line
            raise RunError(f"--rerun {'save' if path else 'spawn'}: {e}; try --rerun off") from None
        self._catch_sigterm()

    # ------------------------------------------------------------------ planning
    def heavy(self, decision: int) -> bool:
        if self._decided[0] != decision:  # decided once per decision, so every caller agrees
            within = self.budget is None or self.spent <= self.budget * self.planned
            self._decided = (decision, decision % self.every == 0 and within)
        return self._decided[1]

    def plan_callback(self, decision: int, env_step: int, elites: int | None = None) -> Callback | None:
        heavy = self.heavy(decision)
        self._mark = time.perf_counter()

        def callback(iteration: int, candidates: Any, returns: Any, state: Mapping[str, Any]) -> None:
            start = time.perf_counter()
            self.planned += start - self._mark  # the evaluation since the last callback
            self._on_iteration(decision, env_step, heavy, elites, candidates, returns, state)
            self._mark = time.perf_counter()
            self.spent += self._mark - start

        return callback

    def top_candidates(self) -> Any | None:
        return self._top

    def _on_iteration(self, decision: int, env_step: int, heavy: bool, elites: int | None,
                      candidates: Any, returns: Any, state: Mapping[str, Any]) -> None:
        rr = self._rr
        it = self._plan_iter
        self._plan_iter += 1
        self._at(decision=decision, env_step=env_step, plan_iter=it)
        r = _np(returns)
        if r.ndim == 2:  # [E, N]: several environments planned together; show environment 0
            r, candidates = r[0], candidates[0]
            state = {k: v[0] for k, v in state.items()}
        shape = tuple(candidates.shape[1:])
        ok = np.isfinite(r)
        order = np.argsort(-np.where(ok, r, -np.inf), kind="stable")  # best first, non-finite last
        finite = r[order[: int(ok.sum())]].astype(np.float64)
        k = min(elites or max(1, math.ceil(0.1 * finite.size)), max(finite.size, 1))
        if finite.size:
            self._style("plan/returns", ["best", "elite mean", "worst elite", "mean"])
            self._scalar("plan/returns", [finite[0], finite[:k].mean(), finite[k - 1], finite.mean()])
        stats, scalars = _summaries(state, shape)
        for name, value in scalars.items():
            self._scalar(f"plan/state/{name}", [value])
        if stats and len(shape) == 2:  # (H, A): the first action is what gets executed
            self._style("plan/first", [f"{name} a{j}" for name in stats for j in range(shape[1])])
            self._scalar("plan/first", np.concatenate([v[0] for v in stats.values()]))
        elif stats and sum(v.size for v in stats.values()) <= 32:  # a few parameters: plot each
            self._style("plan/params", [f"{name} θ{j}" for name, v in stats.items() for j in range(v.size)])
            self._scalar("plan/params", np.concatenate([v.reshape(-1) for v in stats.values()]))
        if not heavy:
            self._top = None
            return
        if finite.size:
            self._log("plan/candidates", rr.BarChart(_thin(finite, _BARS)))  # the elites are its first k bars
        if len(shape) == 2:
            self._log_horizon(stats, shape)
        else:
            for name, value in stats.items():
                self._log(f"plan/params/{name}", rr.BarChart(value.reshape(-1).astype(np.float32)))
        self._top = candidates[order[: self.top].copy()]

    def _log_horizon(self, stats: dict[str, np.ndarray], shape: tuple[int, ...]) -> None:
        """Each statistic ``[H, A]`` as one strip per action dimension; mean ± std as a band."""
        rr, rec = self._rr, self._rec
        h, a = shape
        x = np.linspace(0.0, _WIDTH, h) if h > 1 else np.zeros(1)
        colors = [_PALETTE[j % len(_PALETTE)] for j in range(a)]
        if "plan/horizon" not in self._styled:
            self._styled.add("plan/horizon")
            lines = [[[0, -1], [_WIDTH, -1], [_WIDTH, 1], [0, 1], [0, -1]], [[0, 0], [_WIDTH, 0]]]
            rec.log("plan/horizon/frame", rr.LineStrips2D(lines, colors=[(90, 90, 90)], radii=-0.5), static=True)
            rec.log("plan/horizon/frame/labels", rr.Points2D(
                [[0, -1], [0, 1], [_WIDTH, 1]], labels=["+1", "-1", f"step {h - 1}"], radii=-1.0,
                colors=[(150, 150, 150)], show_labels=True), static=True)  # fmt: skip
        done: set[str] = set()
        for name, value in stats.items():
            if name in done:
                continue
            strips = np.stack([np.stack([x, -value[:, j]], -1) for j in range(a)])
            labels = [f"{name} a{j}" for j in range(a)]
            self._log(f"plan/horizon/{name}", rr.LineStrips2D(strips, colors=colors, radii=-1.5, labels=labels))
            spread = _spread_of(name, stats)
            if spread is not None:
                done.add(spread)
                sd = stats[spread]
                band = np.concatenate([np.stack([x, -(value[:, j] + s * sd[:, j])], -1)[None]
                                       for j in range(a) for s in (1.0, -1.0)])  # fmt: skip
                self._log(f"plan/horizon/{name}_band", rr.LineStrips2D(
                    band, colors=[(*c, 140) for c in colors for _ in (0, 1)], radii=-0.75))

    # ------------------------------------------------------------------ the real environment
    @_charged
    def log_env(self, decision: int, env_step: int, *, action: Any = None, reward: float | None = None,
                episode_return: float | None = None, frame: Any = None) -> None:
        rr = self._rr
        self._at_decision(decision, env_step)
        if action is not None:
            act = _np(action).reshape(-1)
            self._style("env/action", [f"a{j}" for j in range(act.size)])
            self._scalar("env/action", act)
        if reward is not None:
            self._style("env/reward", ["real"], [(44, 160, 44)])
            self._scalar("env/reward", [float(reward)])
        if episode_return is not None:
            self._scalar("env/return", [float(episode_return)])
        if frame is not None and self.heavy(decision):
            image = frame() if callable(frame) else frame
            self._log("env/camera", rr.Image(_image(_np(image))))

    @_charged
    def log_predicted(self, decision: int, env_step: int, reward: float) -> None:
        self._log_predicted(decision, env_step, reward)

    def _log_predicted(self, decision: int, env_step: int, reward: float) -> None:
        if self._predicted == decision:  # once per decision (log_imagined may have logged it already)
            return
        self._at_decision(decision, env_step)
        self._predicted = decision
        self._style("imagined/executed_reward", ["predicted"], [(255, 127, 14)])
        self._scalar("imagined/executed_reward", [float(reward)])

    @_charged
    def log_executed_prediction(self, decision: int, env_step: int, rollout: Callable[[Any], Any], plan: Any) -> None:
        if self._predicted == decision:
            return
        rewards = _np(rollout(plan[None]).rewards).reshape(-1)
        if rewards.size:
            self._log_predicted(decision, env_step, float(rewards[0]))

    def log_fallback(self, decision: int, env_step: int) -> None:
        self._at_decision(decision, env_step)
        self._style("plan/fallback", ["no finite return"], [(214, 39, 40)])
        self._scalar("plan/fallback", [1.0])
        self._log("log", self._rr.TextLog(f"decision {decision}: no candidate had a finite return; executed the "
                                          "previous plan shifted", level="WARN"))

    @_charged
    def log_imagined(self, decision: int, env_step: int, rollout: Any, executed: Any = None, plan: Any = None) -> None:
        if not self.heavy(decision) or rollout is None:
            return
        if callable(rollout):  # an evaluator's rollout method: run it here, on the top candidates and the plan
            if self._top is None:
                return
            rollout, executed = _rollout_top(rollout, self._top, plan)
        if rollout.rewards is None:
            return
        rr = self._rr
        self._at_decision(decision, env_step)
        rewards, returns, states = _np(rollout.rewards), _np(rollout.returns), rollout.states
        if rewards.ndim == 3:  # [E, M, H]
            rewards, returns, states = rewards[0], returns[0], None if states is None else states[0]
        order = np.argsort(-np.where(np.isfinite(returns), returns, -np.inf), kind="stable")[: self.top]
        rewards = rewards[order]
        ex = None if executed is None or executed.rewards is None else _np(executed.rewards).reshape(-1)
        both = rewards if ex is None else np.concatenate([rewards.reshape(-1), ex])
        both = both[np.isfinite(both)]
        lo, hi = (float(both.min()), float(both.max())) if both.size else (0.0, 1.0)
        lo, hi = min(lo, 0.0), hi if hi > min(lo, 0.0) else min(lo, 0.0) + 1.0
        h = rewards.shape[1]
        x = np.linspace(0.0, _WIDTH, h) if h > 1 else np.zeros(1)

        def strip(values: np.ndarray) -> np.ndarray:
            return np.stack([x, -(np.nan_to_num(values, nan=lo) - lo) / (hi - lo)], -1)

        m = len(order)
        shade = np.linspace(1.0, 0.25, m) if m > 1 else np.ones(1)
        colors = [(int(68 + 185 * s), int(1 + 230 * s), int(84 + 40 * s)) for s in shade]  # best brightest
        self._log("imagined/rewards", rr.LineStrips2D(np.stack([strip(v) for v in rewards]), colors=colors,
                                                    radii=-1.0))
        self._log("imagined/rewards/scale", rr.Points2D(
            [[0, 0], [0, -1], [_WIDTH, 0]], labels=[f"{lo:.3g}", f"{hi:.3g}", f"step {h - 1}"],
            radii=-1.0, colors=[(150, 150, 150)], show_labels=True))  # fmt: skip
        if ex is not None:
            self._log("imagined/rewards/executed", rr.LineStrips2D([strip(ex)], colors=[(255, 255, 255)], radii=-2.0,
                                                                 labels=["executed plan"]))
            if ex.size:
                self._log_predicted(decision, env_step, float(ex[0]))
        frames = None if executed is None else _frames(executed.states)
        if frames is None and states is not None and tuple(states.shape)[0] == returns.shape[0]:
            frames = _frames(states[int(order[0])][None])
        if frames is not None:
            self._groups.add("frames")
            self._relayout()
            self._log("imagined/frames", rr.Image(frames))

    # ------------------------------------------------------------------ training
    def log_train(self, step: int, metrics: Mapping[str, float], env_step: int | None = None) -> None:
        self._at(model_step=step, env_step=env_step)
        new = False
        for key, value in metrics.items():
            value = float(value)
            if not math.isfinite(value):  # a plot cannot show it; metrics.jsonl keeps it
                continue
            name = _entity(key)
            if name not in self._metrics:
                self._metrics.append(name)
                new = True
            self._scalar(f"train/{name}", [value])
        if new:
            self._relayout()

    def log_eval(self, env_step: int, episode_return: float, name: str = "eval_return") -> None:
        self._at(env_step=env_step)
        name = _entity(name)
        if name not in self._metrics:
            self._metrics.append(name)
            self._relayout()
        self._scalar(f"train/{name}", [float(episode_return)])

    # ------------------------------------------------------------------ plumbing
    def log_text(self, text: str) -> None:
        self._at()
        self._log("log", self._rr.TextLog(str(text)))

    def flush(self) -> None:
        self._send_scalars()
        self._rec.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._send_scalars()
        self._rec.flush()
        self._rec.disconnect()  # finishes the file: writes the footer
        if self._old_term is not None:
            signal.signal(signal.SIGTERM, self._old_term)
            self._old_term = None

    def _at(self, **timelines: int | None) -> None:
        """Where the next rows go; applied to the stream only when something is logged directly."""
        self._now = {name: int(value) for name, value in timelines.items() if value is not None}
        self._applied = False

    def _log(self, entity: str, archetype: Any) -> None:
        if not self._applied:
            self._rec.reset_time()
            for name, value in self._now.items():
                self._rec.set_time(name, sequence=value)
            self._applied = True
        self._rec.log(entity, archetype)

    def _scalar(self, entity: str, values: Any) -> None:
        """Buffer one row of scalars; rows go out in columns (``send_columns``), since each ``log`` call
        costs far more between planning iterations (cold caches, a thread wake-up) than in a loop."""
        row = np.asarray(values, np.float64).reshape(-1)
        key = (entity, tuple(self._now), row.size)
        times, rows = self._pending.setdefault(key, ({name: [] for name in self._now}, []))
        for name, value in self._now.items():
            times[name].append(value)
        rows.append(row)
        self._pending_rows += 1
        if self._pending_rows >= _FLUSH_ROWS or time.perf_counter() - self._sent > _FLUSH_SECONDS:
            self._send_scalars()

    def _send_scalars(self) -> None:
        rr = self._rr
        for (entity, _, _), (times, rows) in self._pending.items():
            indexes = [rr.TimeColumn(name, sequence=values) for name, values in times.items()]
            self._rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.stack(rows)))
        self._pending.clear()
        self._pending_rows = 0
        self._sent = time.perf_counter()

    def _at_decision(self, decision: int, env_step: int) -> None:
        """Decision and env step, and the last plan iteration so far, so plan_iter views show it too."""
        self._at(decision=decision, env_step=env_step, plan_iter=self._plan_iter - 1 if self._plan_iter else None)

    def _style(self, entity: str, names: list[str], colors: list[tuple[int, int, int]] | None = None) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            colors = colors or [_PALETTE[i % len(_PALETTE)] for i in range(len(names))]  # distinct per series
            self._rec.log(entity, self._rr.SeriesLines(names=names, colors=colors), static=True)

    def _catch_sigterm(self) -> None:
        """SIGTERM -> SystemExit, so ``finally`` blocks and rerun's exit hook write the footer."""
        if self.path is None or threading.current_thread() is not threading.main_thread():
            return
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
            self._old_term = signal.signal(signal.SIGTERM, _terminate)

    def _relayout(self) -> None:
        """Resend the blueprint when a view it depends on appears (new metric, terrain, frames)."""
        key = (frozenset(self._groups), tuple(self._metrics), tuple(self._terrains))
        if key != getattr(self, "_layout_key", None):
            self._layout_key = key
            self._rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)

    def _blueprint(self) -> Any:
        import rerun.blueprint as rrb

        if self.layout == "race":
            return _race_blueprint(rrb, list(self._terrains))
        if self.layout == "train":
            return rrb.Blueprint(_train_view(rrb, self._metrics), _time_panel(rrb, "model_step"),
                                 rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
        mpc = _mpc_view(rrb, "frames" in self._groups)
        if self.layout == "agent":
            return rrb.Blueprint(rrb.Tabs(mpc, _train_view(rrb, self._metrics)), _time_panel(rrb, "env_step"),
                                 rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
        return rrb.Blueprint(mpc, _time_panel(rrb, "decision"), rrb.BlueprintPanel(state="collapsed"),
                             rrb.SelectionPanel(state="collapsed"))


class RerunRaceRecorder(RerunRecorder, RaceRecorder):
    """The race's rerun recording: each terrain as an image, each optimizer's populations as points on it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._colors: dict[str, tuple[int, int, int]] = {}
        self._race: dict[tuple[str, str, int], list[float]] = {}
        super().__init__(*args, **kwargs)

    def log_terrain(self, name: str, image: Any, low: float, high: float,
                    optimum: tuple[float, float] | None = None) -> None:
        rr, rec = self._rr, self._rec
        values = _np(image).astype(np.float64)
        if values.ndim != 2 or values.shape[0] != values.shape[1] or values.shape[0] < 2:
            raise ValueError(f"terrain image must be [R, R] with R >= 2, got {list(values.shape)}")
        name = _entity(name)
        self._terrains[name] = (float(low), float(high), values.shape[0])
        rec.log(f"race/{name}/map/terrain", rr.Image(_colormap(values[::-1])), static=True)
        if optimum is not None:
            rec.log(f"race/{name}/map/optimum", rr.Points2D(self._to_pixels(name, np.asarray([optimum])),
                    colors=[(255, 255, 255)], radii=-4.0, labels=["optimum"]), static=True)  # fmt: skip
        self._relayout()

    def race_callback(self, seeds: int = 1) -> RaceCallback | None:
        def callback(terrain: str, optimizer: str, seed: int, iteration: int, candidates: Any, returns: Any,
                     state: Mapping[str, Any]) -> None:
            if seed < seeds:
                self._on_race(_entity(terrain), _entity(optimizer), seed, iteration, candidates, returns)

        return callback

    def _on_race(self, terrain: str, optimizer: str, seed: int, iteration: int, candidates: Any, returns: Any) -> None:
        rr = self._rr
        key = (terrain, optimizer, seed)
        r = _np(returns).reshape(-1)
        finite = r[np.isfinite(r)]
        counts = self._race.setdefault(key, [0.0, -math.inf])
        counts[0] += r.size
        counts[1] = max(counts[1], float(finite.max()) if finite.size else -math.inf)
        self._at(race_iter=iteration, evaluations=int(counts[0]))
        color = self._colors.setdefault(optimizer, _PALETTE[len(self._colors) % len(_PALETTE)])
        suffix = "" if seed == 0 else f"/seed{seed}"
        points = _np(candidates).reshape(r.size, -1)[:, :2]
        self._log(f"race/{terrain}/map/{optimizer}{suffix}", rr.Points2D(self._to_pixels(terrain, points),
                                                                      colors=[color], radii=-2.5))
        if math.isfinite(counts[1]):
            self._style(f"race/{terrain}/best/{optimizer}{suffix}", [f"{optimizer}{suffix}"], [color])
            self._scalar(f"race/{terrain}/best/{optimizer}{suffix}", [counts[1]])

    def _to_pixels(self, terrain: str, points: np.ndarray) -> np.ndarray:
        """Terrain coordinates ``[N, 2]`` to image pixels (y flipped so it points up), as ``log_terrain`` drew it."""
        if terrain not in self._terrains:
            return points
        low, high, res = self._terrains[terrain]
        scale = (res - 1) / (high - low)
        return np.stack([(points[:, 0] - low) * scale + 0.5, (high - points[:, 1]) * scale + 0.5], -1)


def _terminate(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


# ---------------------------------------------------------------------- blueprints
def _time_panel(rrb: Any, timeline: str) -> Any:
    """A slim time panel on ``timeline`` that follows the newest data (the end of a finished run)."""
    return rrb.TimePanel(timeline=timeline, play_state="following", state="collapsed")


def _mpc_view(rrb: Any, frames: bool) -> Any:
    """Camera, imagined rollouts and the distribution over the horizon on top; returns over time below."""
    top = [
        rrb.Spatial2DView(origin="env/camera", name="camera"),
        rrb.Spatial2DView(origin="imagined/rewards", name="imagined reward per step: top candidates (up = more)"),
        rrb.Spatial2DView(origin="plan/horizon", name="planned actions over the horizon: mean ± std"),
    ]
    if frames:
        top.append(rrb.Spatial2DView(origin="imagined/frames", name="imagined frames: best candidate"))
    bottom = [
        rrb.TimeSeriesView(origin="env/return", name="episode return"),
        rrb.TimeSeriesView(contents=["env/reward", "imagined/executed_reward"], name="reward: real vs predicted"),
        rrb.TimeSeriesView(origin="plan/returns", name="imagined returns per iteration"),
        rrb.BarChartView(origin="plan/candidates", name="candidate returns, sorted"),
    ]
    middle = [
        rrb.TimeSeriesView(origin="plan/first", name="first planned action: distribution per iteration"),
        rrb.TimeSeriesView(origin="env/action", name="executed action"),
    ]
    return rrb.Vertical(rrb.Horizontal(*top), rrb.Horizontal(*bottom), rrb.Horizontal(*middle),
                        row_shares=[3, 2, 2], name="planning")


def _train_view(rrb: Any, metrics: list[str]) -> Any:
    views = [rrb.TimeSeriesView(origin=f"train/{m}", name=m) for m in metrics]
    return rrb.Grid(*views, name="training") if views else rrb.Grid(rrb.TimeSeriesView(origin="train"),
                                                                    name="training")


def _race_blueprint(rrb: Any, terrains: list[str]) -> Any:
    columns = [rrb.Vertical(rrb.Spatial2DView(origin=f"race/{t}/map", name=f"{t}: populations"),
                            rrb.TimeSeriesView(origin=f"race/{t}/best", name=f"{t}: best so far"),
                            row_shares=[3, 2]) for t in terrains]  # fmt: skip
    body = rrb.Horizontal(*columns) if columns else rrb.Spatial2DView(origin="race")
    return rrb.Blueprint(body, _time_panel(rrb, "evaluations"), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"))


# ---------------------------------------------------------------------- viewing
def viewer_binary() -> str:
    """The native ``rerun`` viewer the SDK's wheel ships (the binary itself, else the ``rerun`` shim)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file():
            return str(binary)
    shim = Path(sys.executable).parent / "rerun"
    found = str(shim) if shim.is_file() else shutil.which("rerun")
    if found is None:
        raise RunError("the rerun viewer was not found; install rerun-sdk (it ships the `rerun` command)")
    return found


def render_screenshot(recording: Path, png: Path, size: str = "1280x720", timeout: float = 180.0) -> Path:
    """Render ``recording`` in rerun's native viewer running headless into ``png`` (written atomically).

    Needs a Vulkan driver; Mesa's software one (Debian ``mesa-vulkan-drivers``) is enough. Unlike
    ``rerun --screenshot-to``, which may shoot before the data has loaded, this drives the viewer over
    its control API: open the file, wait until nothing is loading, follow the newest data, then shoot.
    """
    from rerun.experimental import ViewerClient

    deadline = time.monotonic() + timeout
    with socket.socket() as s:  # a free loopback port for this viewer alone
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory(prefix="rerun-shot-") as tmp:
        env = {**os.environ, "RERUN_APP_ONLY": "true"}  # no analytics opt-in prompt
        env.setdefault("WGPU_BACKEND", "vulkan")
        env.setdefault("RUST_LOG", "error")  # warnings would show as toasts in the picture
        env.setdefault("XDG_RUNTIME_DIR", tmp)
        log = Path(tmp) / "viewer.log"
        cmd = [viewer_binary(), "--headless", "--hide-welcome-screen", "--bind", "127.0.0.1", "--port", str(port),
               "--window-size", size]  # fmt: skip
        with log.open("wb") as sink:
            proc = subprocess.Popen(cmd, env=env, stdout=sink, stderr=sink, cwd=tmp, start_new_session=True)
        try:
            client = _connect(ViewerClient, port, proc, deadline, log)
            client.open(str(Path(recording).resolve()))
            while client.get_state().loading:
                _check_alive(proc, deadline, log, "loading the recording")
                time.sleep(0.2)
            client.set_time(play_state="following")  # the end of a finished run, the live edge of a running one
            time.sleep(1.0)  # let the views fetch their chunks and paint
            data = client.take_screenshot()
        finally:
            _stop(proc)
    if not data:
        raise RunError("the headless viewer returned an empty screenshot")
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(png, data)
    return png


def _connect(client_type: Any, port: int, proc: subprocess.Popen, deadline: float, log: Path) -> Any:
    """A client of the viewer on ``port`` once it answers."""
    while True:
        _check_alive(proc, deadline, log, "starting")
        try:
            client = client_type.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            client.get_state()
            return client
        except Exception:  # not listening yet
            time.sleep(0.3)


def _check_alive(proc: subprocess.Popen, deadline: float, log: Path, doing: str) -> None:
    if proc.poll() is not None:
        lines = [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
        why = lines[-1].strip() if lines else f"exit status {proc.returncode}"
        raise RunError(f"the headless viewer stopped while {doing}: {why}")
    if time.monotonic() > deadline:
        raise RunError(f"the headless viewer timed out while {doing}")


def _stop(proc: subprocess.Popen) -> None:
    """End the viewer this module started: its own process group (a shim and its child), nothing else."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
            proc.wait(10)
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            continue


# ---------------------------------------------------------------------- conversions
def _np(x: Any) -> np.ndarray:
    """A numpy array from a tensor (any device or dtype), array or number."""
    if hasattr(x, "detach"):
        x = x.detach()
        x = (x.float() if x.is_floating_point() else x).cpu().numpy()
    return np.asarray(x)


def _summaries(state: Mapping[str, Any], shape: tuple[int, ...]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Split an optimizer state into statistics of one candidate's shape and scalars.

    ``[*shape]`` entries (mean, std, incumbent, ...) are kept as they are; populations ``[P, *shape]``
    (GA's population, Nelder-Mead's simplex, iCEM's elites) become ``<name>_mean`` and ``<name>_std``;
    one-element entries (step sizes, temperatures) are scalars; anything else (covariance matrices, by
    name, and returns) is left out.
    """
    stats: dict[str, np.ndarray] = {}
    scalars: dict[str, float] = {}
    for key, value in state.items():
        a = _np(value)
        name = _entity(key)
        if _COVARIANCE.fullmatch(name):  # [d, d] would pass for a population of d candidates
            continue
        if a.shape == shape and a.size > 1:
            stats[name] = a.astype(np.float64)
        elif a.ndim == len(shape) + 1 and a.shape[1:] == shape and a.shape[0] > 1:
            a = a.astype(np.float64)
            ok = np.isfinite(a).reshape(a.shape[0], -1).all(1)
            if ok.any():
                stats[f"{name}_mean"] = a[ok].mean(0)
                stats[f"{name}_std"] = a[ok].std(0)
        elif a.size == 1 and np.issubdtype(a.dtype, np.number):
            scalars[name] = float(a.reshape(-1)[0])
    return stats, scalars


def _rollout_top(rollout: Callable[[Any], Any], top: Any, plan: Any) -> tuple[Any, Any]:
    """``rollout`` of the top candidates ``[M, *shape]`` and, in the same batch, the plan ``[*shape]``."""
    import torch

    if plan is None:
        return rollout(top), None
    both = rollout(torch.cat([top, torch.as_tensor(plan, dtype=top.dtype, device=top.device)[None]]))
    m = top.shape[0]

    def part(x: Any, sl: slice) -> Any:
        return None if x is None else x[sl]

    def split(sl: slice) -> SimpleNamespace:
        return SimpleNamespace(returns=both.returns[sl], rewards=part(both.rewards, sl), states=part(both.states, sl))

    return split(slice(0, m)), split(slice(m, m + 1))


def _thin(sorted_values: np.ndarray, most: int) -> np.ndarray:
    """At most ``most`` of ``sorted_values`` at evenly spaced ranks (first and last kept), float32."""
    n = sorted_values.size
    if n > most:
        sorted_values = sorted_values[np.linspace(0, n - 1, most).round().astype(int)]
    return sorted_values.astype(np.float32)


def _spread_of(name: str, stats: Mapping[str, np.ndarray]) -> str | None:
    """The statistic that measures ``name``'s spread (``mean`` -> ``std``/``sigma``), if logged."""
    if name.endswith("_mean") and f"{name[:-5]}_std" in stats:
        return f"{name[:-5]}_std"
    if name in ("mean", "mu", "loc"):
        return next((s for s in ("std", "sigma", "scale") if s in stats), None)
    return None


def _image(a: np.ndarray) -> np.ndarray:
    """An image as uint8 ``[h, w]``/``[h, w, 3|4]``: channel-first moved last; floats in [0, 1] (or
    PlaNet's centred [-0.5, 0.5]) scaled to 0..255."""
    if a.ndim == 3 and a.shape[0] in (1, 3, 4) and a.shape[-1] not in (1, 3, 4):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.dtype != np.uint8:
        a = a.astype(np.float32)
        if a.size and np.nanmin(a) < 0:
            a = a + 0.5
        a = np.clip(np.nan_to_num(a) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return a


def _frames(states: Any) -> np.ndarray | None:
    """``[1, H, ...]`` imagined observations as one image of the H frames side by side, if they are images."""
    if states is None:
        return None
    a = _np(states)
    colour = a.ndim == 5  # [1, H, C, h, w] or [1, H, h, w, C]
    grey = a.ndim == 4 and a.shape[-1] > 4  # [1, H, h, w]
    if not (colour or grey) or a.shape[0] != 1:
        return None
    a = a[0]
    frames = [_image(f) for f in a]
    if frames[0].ndim not in (2, 3) or min(frames[0].shape[:2]) < 8:
        return None
    return np.concatenate(frames, axis=1)


def _colormap(values: np.ndarray) -> np.ndarray:
    """``[R, R]`` values to a viridis-like RGB image ``[R, R, 3]`` (uint8), low dark blue to high yellow."""
    anchors = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)
    finite = values[np.isfinite(values)]
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    t = np.clip((np.nan_to_num(values, nan=lo) - lo) / (hi - lo if hi > lo else 1.0), 0, 1) * (len(anchors) - 1)
    i = np.minimum(t.astype(int), len(anchors) - 2)
    f = (t - i)[..., None]
    return (anchors[i] * (1 - f) + anchors[i + 1] * f + 0.5).astype(np.uint8)


def _entity(name: str) -> str:
    """A name safe as (part of) an entity path: letters, digits, ``_-.`` and ``/`` between parts."""
    parts = [re.sub(r"[^A-Za-z0-9_.\-]+", "_", p).strip("_") or "_" for p in str(name).split("/") if p]
    return "/".join(parts) or "_"


def check_recording(path: Path) -> tuple[Path, bool]:
    """The .rrd to open (a folder means its recording.rrd) and whether it has a footer; bad input -> UsageError."""
    if path.is_dir():
        path = path / "recording.rrd"
    if not path.is_file():
        raise UsageError(f"{path}: no such recording file")
    try:
        with path.open("rb") as f:
            head = f.read(4)
            f.seek(max(0, path.stat().st_size - 64))
            tail = f.read()
    except OSError as e:
        raise UsageError(f"{path}: cannot read ({e.strerror})") from None
    if head != MAGIC:
        raise UsageError(f"{path}: not a rerun recording (.rrd files start with {MAGIC.decode()})")
    return path, FOOTER in tail


def software_vulkan() -> bool:
    """Whether a Vulkan driver is installed (lavapipe or any other ICD) for the headless viewer."""
    return any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in ICD_DIRS)
