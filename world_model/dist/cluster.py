"""Starting or joining Ray, with the errors as the scripts report them."""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from world_model.cli import RunError, UsageError

#: How long joining a cluster may take before the sweep gives up (seconds).
CONNECT_TIMEOUT = 30.0


def _reachable(address: str, timeout: float) -> None:
    """Wait until ``host:port`` accepts TCP connections, at most ``timeout`` seconds; RunError if it never does."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise UsageError(f"--address {address!r}: expected HOST:PORT (the head's GCS address) or auto")
    deadline, last = time.monotonic() + timeout, None
    while True:
        try:
            with socket.create_connection((host or "127.0.0.1", int(port)), timeout=min(5.0, timeout)):
                return
        except OSError as e:
            last = e
        if time.monotonic() >= deadline:
            raise RunError(f"--address {address}: no Ray head reachable there within {timeout:.0f} s ({last})")
        time.sleep(0.5)


def start(workers: int | None = None, address: str | None = None, timeout: float = CONNECT_TIMEOUT) -> Any:
    """Join the cluster at ``address`` (bounded by ``timeout``), or start a local instance of ``workers`` CPUs
    (no dashboard). Returns the ``ray`` module."""
    try:
        import ray
    except ImportError:  # the dist extra is optional: say which flag needs it and how to get it
        flag = f"--address {address}" if address else f"--workers {workers}"
        raise UsageError(f"{flag} needs Ray, which is not installed here: pip install -e '.[dist]' "
                         f"(or --workers 1, which runs without it)") from None

    if ray.is_initialized():
        return ray
    # The workers are told the MuJoCo backend the driver chose (world_model.cli set it).
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    runtime_env = {"env_vars": env} if env else None
    if address:
        if address != "auto":
            _reachable(address, timeout)
        try:
            ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, logging_level="ERROR")
        except Exception as e:  # ConnectionError and Ray's own: one line
            raise RunError(f"--address {address}: cannot join the Ray cluster ({e})") from None
        return ray
    # Ray runs its workers at nice 15 by default, behind any other job on the machine: here the
    # workers do the work, so they run at the driver's priority.
    os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        ray.init(address="local", num_cpus=workers, include_dashboard=False, runtime_env=runtime_env,
                 log_to_driver=False, logging_level="ERROR")  # fmt: skip
    except Exception as e:  # e.g. its node timing out on a machine too loaded to start it: one line
        raise RunError(f"--workers {workers}: the local Ray instance did not start ({e})") from None
    return ray


def stop() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()
