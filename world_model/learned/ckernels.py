"""The C kernels of ``kernels.c`` (the fused imagination, the update's observe loop), compiled on first use, called
through ctypes.

``load()`` returns the loaded library, or None when it cannot be had (no C compiler, a failed build,
``LATENT_MPC_KERNELS=0``, or not x86-64/aarch64 Linux); ``why_not()`` then says why, and the fast
path stays in eager torch. The build is one ``cc`` call (~1 s, no torch headers, no ninja) into
``$LATENT_MPC_CACHE`` (default ``~/.cache/latent-mpc``), named by a hash of the source, the flags and
the CPU's feature flags (``-march=native``), written atomically so concurrent processes may race.

Why C and ctypes rather than a torch extension: the kernels only read and write float32 arrays, so
they need no torch ABI; ctypes costs ~2 µs per call, and one evaluation of a population is one call.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

SOURCE = Path(__file__).with_name("kernels.c")
# -ffinite-math-only -fno-signed-zeros let GCC if-convert the clamps (see kernels.c); no reassociation.
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-fno-math-errno", "-ffinite-math-only",
         "-fno-signed-zeros", "-fPIC", "-shared")  # fmt: skip

_lock = threading.Lock()
_state: dict[str, object] = {}

_P, _I, _F = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float


#: How much slower planning is in eager torch than with the kernels (BENCHMARKS.md, "Planner speed": the
#: AVX-512 Xeons; 1.2-1.4x on an AVX2 Zen 3).
EAGER_SLOWDOWN = "about 1.4-1.7x"

#: Reward head layers the C imagination takes (``MAX_HEAD`` in kernels.c).
MAX_HEAD = 8


#: ``observe_loop``'s pointer fields, in order.
OBSERVE_POINTERS = ("f_w1z", "f_wih", "f_whh", "f_wq1h", "f_wq2", "b_wq2", "b_wq1h", "b_wih", "b_whh", "b_w1z",
                    "b_ih", "b_hh", "bq2", "a_part", "e_part", "noise", "hs", "zs", "x", "gh", "rz", "n", "hmn", "q",
                    "o", "std", "d_h", "d_z", "d_m", "d_s", "d_o", "d_qpre", "d_gi", "d_gh", "d_xpre", "carry_h",
                    "carry_z", "scratch")  # fmt: skip


class RSSMWeights(ctypes.Structure):
    """``rssm_weights`` of kernels.c: sizes and pointers to the packed weights (``fast.pack_weights``)."""

    _fields_ = [("D", _I), ("S", _I), ("U", _I), ("A", _I), *((name, _P) for name in ("w_x", "b_x", "w_gx", "w_gh",
                "b_g", "w_p1", "b_p1", "w_p2", "b_p2")), ("n_head", _I), ("head_width", _I * MAX_HEAD),
                ("w_head", _P * MAX_HEAD), ("b_head", _P * MAX_HEAD), ("min_std", _F)]  # fmt: skip


class ObserveLoop(ctypes.Structure):
    """``observe_loop`` of kernels.c: the training update's observe loop (``fused._Loop``), sizes and pointers."""

    _fields_ = [*((name, _I) for name in ("L", "B", "S", "D", "H", "wants_state")), ("min_std", _F),
                *((name, _P) for name in OBSERVE_POINTERS)]  # fmt: skip


class RSSMPairs(ctypes.Structure):
    """``rssm_pairs`` of kernels.c: the bfloat16 pair-packed matmul weights of ``rssm_imagine_bf16``
    (``fast.pack_pairs``)."""

    _fields_ = [*((name, _P) for name in ("w_x", "w_gx", "w_gh", "w_p1", "w_p2")), ("w_head", _P * MAX_HEAD),
                ("n_value", _I), ("value_width", _I * MAX_HEAD), ("w_value", _P * MAX_HEAD),
                ("b_value", _P * MAX_HEAD), ("w_value_q", _P * MAX_HEAD)]  # fmt: skip


_W = ctypes.POINTER(RSSMWeights)
#: name -> (argument types, return type)
SIGNATURES = {
    "rssm_workspace": ((_W, _I, _I), _I),
    "rssm_imagine": ((_W, _I, _I, _I, _P, _I, _P, _I, _P, _P, _I, _I, _P, _I, _P, _I, _I, _P), None),
    "rssm_workspace_bf16": ((_W, ctypes.POINTER(RSSMPairs), _I, _I), _I),
    "rssm_imagine_bf16": ((_W, ctypes.POINTER(RSSMPairs), _I, _I, _I, _P, _I, _P, _I, _P, _P, _I, _I, _P, _I, _P, _I,
                           _I, _P, _I, _P), _I),
    "rssm_has_bf16": ((), _I),
    "rssm_build": ((), ctypes.c_char_p),
    "observe_forward": ((ctypes.POINTER(ObserveLoop),), None),
    "observe_backward": ((ctypes.POINTER(ObserveLoop),), None),
    "pack16": ((_P, _I, _I, _I, _I, _P), None),
    "fma_peak": ((_I, _P), ctypes.c_uint64),
    "fma_peak_flops_per_iter": ((), _I),
}


def cache_dir() -> Path:
    root = os.environ.get("LATENT_MPC_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "latent-mpc"


def _cpu_flags() -> str:
    for line in _cpuinfo():
        if line.startswith(("flags", "Features")):
            return line
    return platform.processor()


def cpu_model() -> str:
    """The CPU's ``model name`` (lscpu's Model name), for labelling speed figures."""
    for line in _cpuinfo():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _cpuinfo() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return []


def simd_flags() -> list[str]:
    """The CPU's SIMD feature flags that matter to the kernels (AVX2, FMA, the AVX-512 subsets, AMX)."""
    have = set(_cpu_flags().split(":", 1)[-1].split())
    return sorted(f for f in have if f in ("avx2", "fma") or f.startswith(("avx512", "amx")))


def flags() -> tuple[str, ...]:
    """``FLAGS`` and the extra ones in ``$LATENT_MPC_CFLAGS`` (e.g. ``-mno-avx512f`` builds the portable path)."""
    return FLAGS + tuple(os.environ.get("LATENT_MPC_CFLAGS", "").split())


def _build(compiler: str) -> Path:
    source, cflags = SOURCE.read_bytes(), flags()
    key = hashlib.sha256(b"\0".join([source, " ".join(cflags).encode(), compiler.encode(), _cpu_flags().encode(),
                                     platform.machine().encode()])).hexdigest()[:16]  # fmt: skip
    target = cache_dir() / f"kernels-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".kernels-", suffix=".so")
    os.close(fd)
    try:
        proc = subprocess.run([compiler, *cflags, "-o", tmp, str(SOURCE)], capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed: {proc.stderr.strip()[-500:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def compiler() -> str | None:
    """The C compiler the kernels are built with: ``$CC``, else ``cc`` or ``gcc`` on PATH (None: none)."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def open_library(path: str | Path) -> ctypes.CDLL:
    """A built kernels library with ``SIGNATURES``' argument and return types set."""
    lib = ctypes.CDLL(str(path))
    for name, (argtypes, restype) in SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = argtypes, restype
    return lib


def load() -> ctypes.CDLL | None:
    """The kernels library (built and loaded once per process), or None; see ``why_not``."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]  # type: ignore[return-value]
        lib, reason = None, None
        cc = compiler()
        if os.environ.get("LATENT_MPC_KERNELS", "1") == "0":
            reason = "disabled by LATENT_MPC_KERNELS=0"
        elif platform.system() != "Linux" or platform.machine() not in ("x86_64", "aarch64"):
            reason = f"not built on {platform.system()} {platform.machine()}"
        elif cc is None:
            reason = "no C compiler (cc or gcc) on PATH"
        else:
            try:
                lib = open_library(_build(cc))
            except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as e:
                lib, reason = None, f"build failed: {e}"
        _state["lib"], _state["reason"] = lib, reason
        if lib is None and not reason.startswith("disabled"):
            # Once per process (load() caches its answer); turning the kernels off on purpose stays silent.
            print(f"latent-mpc: the planner's C kernels are unavailable ({reason.splitlines()[0][:300]}); planning "
                  f"runs in eager torch, {EAGER_SLOWDOWN} slower (LATENT_MPC_KERNELS=0 silences this)",
                  file=sys.stderr)  # fmt: skip
        return lib


def build_info() -> dict[str, object] | None:
    """What the loaded build is: its vector path (``avx512``, ``avx2``, ...), tile rows, compiler flags, and
    the CPU it runs on (model and SIMD flags); None when the kernels are not loaded."""
    lib = load()
    if lib is None:
        return None
    path, *tiles = lib.rssm_build().decode().split()
    return {"path": path, **{k.lower(): int(v) for k, v in (t.split("=") for t in tiles)}, "flags": list(flags()),
            "cpu": cpu_model(), "cpu_simd": simd_flags()}  # fmt: skip


def why_not() -> str | None:
    """Why ``load()`` returned None (None when it loaded or was not tried)."""
    return _state.get("reason")  # type: ignore[return-value]
