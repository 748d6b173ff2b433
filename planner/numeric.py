"""Fast numeric evaluation of CasADi functions from Python.

Why: calling a CasADi Function with numpy arguments and converting its DM results back costs
more than the evaluation itself (measured on the MPC's QP-data function: 300 us per call,
of which ~230 us is DM -> numpy conversion; 90 us with `Function.buffer`, ~10 us compiled).
`Evaluator` binds numpy arrays to a function's inputs and outputs once (zero copy), and
`compile_function` optionally turns the function into C, compiled once and cached on disk by
the hash of its source, so the ~5 s compile is paid once per cost set and machine.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np


class Evaluator:
    """Zero-copy evaluation of `fn`. `__call__(*args)` copies the arguments into the bound
    input arrays, evaluates, and returns the bound output arrays: views that the next call
    overwrites (copy what you keep)."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buf, self._eval = fn.buffer()  # keep _buf alive: _eval points into it
        self.ins = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.ins):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outs):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for dst, src in zip(self.ins, args):
            dst[:] = src
        self._eval()
        return self.outs


def default_cache_dir() -> Path:
    root = os.environ.get("EGOFLOW_CACHE_DIR") or os.path.join(os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache")), "egoflow")
    return Path(root) / "casadi"


def compile_function(fn: ca.Function, cache_dir: Path | None = None, flags: tuple[str, ...] = ("-O2",)) -> tuple[ca.Function, str]:
    """`fn` compiled to C and loaded back, or `fn` itself when that is not possible.

    Returns (function, note): note is "" on success, else why the interpreted function is used
    (no C compiler, compile error, unwritable cache)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return fn, "no C compiler found: CasADi functions interpreted"
    cache_dir = cache_dir or default_cache_dir()
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            cname = f"{fn.name()}.c"
            cg = ca.CodeGenerator(cname, {"with_header": False})
            cg.add(fn)
            cg.generate(tmp + os.sep)
            src = Path(tmp, cname).read_bytes()
            key = hashlib.sha256(src + " ".join(flags).encode()).hexdigest()[:20]
            so = cache_dir / f"{fn.name()}_{key}.so"
            if not so.exists():
                tmp_so = Path(tmp, so.name)
                subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", str(tmp_so), str(Path(tmp, cname))],
                               check=True, capture_output=True, timeout=300)
                # Atomic: a concurrent process never loads a half-written library.
                part = so.with_suffix(f".{os.getpid()}.part")
                shutil.copyfile(tmp_so, part)
                os.replace(part, so)
        return ca.external(fn.name(), str(so)), ""
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        return fn, f"compiling {fn.name()} failed ({type(exc).__name__}): CasADi functions interpreted"
