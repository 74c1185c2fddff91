"""Run ``python SCRIPT ARGS`` in a fresh process without paying for torch's import every time.

The tests run the scripts about two hundred times, and each run spent most of its few seconds importing
torch, numpy and MuJoCo. One server per test worker (this file run as a program) imports them once and
forks a child per run: a new process with its own exit code, its stdout and stderr on files at the file
descriptor level, stdin on /dev/null, the caller's environment and folder, and ``SCRIPT`` run as
``__main__``, so an uncaught exception prints its traceback and exits 1 as in a plain ``python`` run.
The server never runs a torch operation, so no thread pool exists to be broken by the fork.

A run whose environment differs from the server's (apart from pytest's own ``PYTEST_CURRENT_TEST``)
is started as a plain subprocess instead, since torch and MuJoCo read some variables at import;
``LATENT_MPC_TESTS_FORK=0`` starts every run that way.
"""

from __future__ import annotations

import json
import os
import runpy
import select
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

IGNORED = {"PYTEST_CURRENT_TEST"}


def _comparable(env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if k not in IGNORED}


def _serve() -> None:
    import mujoco  # noqa: F401  what every script imports first: the cost the fork saves
    import numpy  # noqa: F401
    import torch  # noqa: F401

    requests, replies = sys.stdin.buffer, sys.stdout.buffer
    replies.write(b'{"ready": true}\n')
    replies.flush()
    for line in requests:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(req)  # exits; never returns to this loop
        replies.write(json.dumps({"pid": pid}).encode() + b"\n")
        replies.flush()
        _, status = os.waitpid(pid, 0)
        replies.write(json.dumps({"rc": os.waitstatus_to_exitcode(status)}).encode() + b"\n")
        replies.flush()


def _child(req: dict) -> None:
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    for fd, path in ((1, req["stdout"]), (2, req["stderr"])):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(f, fd)
        os.close(f)
    sys.argv = list(req["argv"])
    runpy.run_path(req["argv"][0], run_name="__main__")
    raise SystemExit(0)  # the script returned: exit as the interpreter would, atexit handlers included


class _Server:
    def __init__(self) -> None:
        self.env = _comparable(dict(os.environ))
        # -P: the server's own folder (tests/) is not put on sys.path, as it is not for a script's run
        self.proc = subprocess.Popen([sys.executable, "-P", __file__], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, bufsize=0, env=self.env)
        self.buf = b""
        self.lock = threading.Lock()
        ready = self._reply(timeout=300)
        if ready != {"ready": True}:
            raise RuntimeError(f"the warm python did not start: {ready}")

    def _reply(self, timeout: float | None) -> dict | None:
        """The next reply line, or None if none came within ``timeout`` seconds."""
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.buf:
            if not select.select([fd], [], [], timeout)[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"the warm python exited with {self.proc.wait()}")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return json.loads(line)

    def run(self, argv: list[str], env: dict[str, str], cwd: Path, timeout: float | None
            ) -> subprocess.CompletedProcess:
        with self.lock, tempfile.TemporaryDirectory(prefix="warm-python-") as tmp:
            out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
            req = {"argv": argv, "env": env, "cwd": str(cwd), "stdout": str(out), "stderr": str(err)}
            self.proc.stdin.write(json.dumps(req).encode() + b"\n")
            pid = self._reply(timeout=60)["pid"]
            done = self._reply(timeout)
            if done is None:  # as subprocess.run does on a timeout: kill the child, then raise
                os.kill(pid, signal.SIGKILL)
                self._reply(timeout=None)
                raise subprocess.TimeoutExpired(argv, timeout, out.read_bytes(), err.read_bytes())
            return subprocess.CompletedProcess(argv, done["rc"], out.read_text(errors="replace"),
                                               err.read_text(errors="replace"))


_server: _Server | None = None


def run_python(argv: list[object], *, cwd: Path, timeout: float | None = None, env: dict[str, str] | None = None
               ) -> subprocess.CompletedProcess:
    """``subprocess.run([sys.executable, *argv], capture_output=True, text=True, ...)``, forked when it can be."""
    global _server
    argv = [str(a) for a in argv]
    env = dict(os.environ) if env is None else dict(env)
    if os.environ.get("LATENT_MPC_TESTS_FORK") != "0":
        if _server is None:
            _server = _Server()
        if _comparable(env) == _server.env:
            return _server.run(argv, env, cwd, timeout)
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=cwd)


if __name__ == "__main__":
    _serve()
