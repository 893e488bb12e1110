"""Compile CasADi functions to C with the system compiler, cache the shared library, call it via ctypes.

The one module of the MPC package that does I/O (the cache and the compiler): a build step,
like loading a plug-in, done once when an agent's MPC is built, never inside a solve.

    lib = compile_functions("cmda_nmpc", [f, g])    # builds or reuses <cache>/cmda_nmpc-<hash>.so
    out = lib["f"](x, y)                             # tuple of numpy arrays (dense, column-major)

* The cache key is the SHA-256 of the generated C source, the compiler command and its version:
  a changed model (or horizon, weights, CasADi version) gives different code, hence a new file;
  an unchanged one is loaded without compiling.
* The cache directory is ``$CMDA_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/cmda/mpc`` (default
  ``~/.cache/cmda/mpc``). Builds go to a temporary directory inside it and are renamed into place
  (atomic), so concurrent processes never load a partial file.
* The compiler is ``$CMDA_CC`` or ``gcc``; without one every build raises :class:`CodegenError`
  and the caller falls back to CasADi's own virtual machine (``compile=False``).
* Calls go straight to the generated ``int f(const double** arg, double** res, long long* iw,
  double* w, int mem)`` through ctypes with preallocated buffers (a few microseconds, against
  tens for a CasADi ``Function`` call from Python). Every input and output must be dense (wrap
  outputs in ``casadi.densify``); values are column-major. Returned arrays are fresh copies
  (``CFunction.views``: the function's own buffers, valid until its next call; ``CFunction.bind``:
  an input read from another function's output buffer, no copy).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

CFLAGS = ("-O2", "-fPIC", "-shared")
# the SQP's per-iteration functions: faster at -O3 than at -O2 (a one-off comparison) for a longer
# compile; IEEE arithmetic either way (no -ffast-math). The other builds (IPOPT's
# derivatives, cmda check's model bounds: compile time matters there, issue #21) stay at -O2.
FAST = ("-O3", "-fPIC", "-shared")


class CodegenError(RuntimeError):
    """The C compiler is missing or failed."""


def compiler() -> str:
    return os.environ.get("CMDA_CC", "gcc")


def cache_dir(override: str | os.PathLike[str] | None = None) -> Path:
    if override is not None:
        p = Path(override)
    elif os.environ.get("CMDA_CACHE_DIR"):
        p = Path(os.environ["CMDA_CACHE_DIR"])
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        p = Path(base) / "cmda" / "mpc"
    p.mkdir(parents=True, exist_ok=True)
    return p


def _compiler_id(cc: str) -> str:
    exe = shutil.which(cc)
    if exe is None:
        raise CodegenError(f"C compiler {cc!r} not found (install gcc, set CMDA_CC, or use compile=False)")
    try:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30, check=False).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise CodegenError(f"{cc} --version failed: {exc}") from None
    return out.splitlines()[0] if out else exe


def generate_source(name: str, functions: list[ca.Function]) -> str:
    for f in functions:
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"{f.name()}: input {i} is not dense")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise ValueError(f"{f.name()}: output {i} is not dense (wrap it in casadi.densify)")
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for f in functions:
        cg.add(f)
    return cg.dump()


def source_hash(src: str, cc: str, flags: tuple[str, ...] = CFLAGS) -> str:
    key = "\n".join([src, cc, " ".join(flags), _compiler_id(cc)])
    return hashlib.sha256(key.encode()).hexdigest()[:20]


class CFunction:
    """One generated function called through ctypes with preallocated, dense buffers."""

    def __init__(self, lib: ctypes.CDLL, f: ca.Function):
        self.name = f.name()
        self._fn = getattr(lib, self.name)
        work = getattr(lib, f"{self.name}_work")
        ll = ctypes.c_longlong
        sz = [ll(0) for _ in range(4)]
        work.argtypes = [ctypes.POINTER(ll)] * 4
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise CodegenError(f"{self.name}_work failed")
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        self.shape_in = [(f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
        self.shape_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._in = [np.zeros(r * c) for r, c in self.shape_in]
        self._out = [np.zeros(r * c) for r, c in self.shape_out]
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * max(n_arg, len(self._in)))(*[a.ctypes.data_as(dp) for a in self._in])
        self._res = (dp * max(n_res, len(self._out)))(*[a.ctypes.data_as(dp) for a in self._out])
        self._fn.argtypes = [ctypes.POINTER(dp), ctypes.POINTER(dp), ctypes.POINTER(ll), dp, ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._iw_p = self._iw.ctypes.data_as(ctypes.POINTER(ll))
        self._w_p = self._w.ctypes.data_as(dp)

    def __call__(self, *args: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """Inputs: arrays whose ``ravel()`` is the column-major vector of each input (vectors as is)."""
        return tuple(o.copy() for o in self.views(*args))

    def bind(self, i: int, array: np.ndarray) -> None:
        """Read input ``i`` from ``array`` itself (e.g. another function's output buffer), no copy:
        pass ``None`` for it in :meth:`views`. ``array``: float64, C-contiguous, of the input's size."""
        r, c = self.shape_in[i]
        if array.dtype != np.float64 or not array.flags.c_contiguous or array.size != r * c:
            raise ValueError(f"{self.name}: input {i} needs {r * c} contiguous float64 values")
        self._in[i] = array
        self._arg[i] = array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def views(self, *args: np.ndarray | float | None) -> list[np.ndarray]:
        """As a call, but the outputs are the function's own buffers: valid until its next call.
        ``None``, or the bound array itself: that input is not copied."""
        if len(args) != len(self._in):
            raise TypeError(f"{self.name}: {len(self._in)} inputs expected, got {len(args)}")
        for buf, a in zip(self._in, args):
            if a is None or a is buf:
                continue
            buf[:] = a.reshape(-1) if isinstance(a, np.ndarray) else np.ravel(a)  # reshape: ravel, minus a call
        if self._fn(self._arg, self._res, self._iw_p, self._w_p, 0) != 0:
            raise CodegenError(f"{self.name} returned an error")
        return self._out


@dataclass(frozen=True)
class CompiledLibrary:
    path: Path
    rebuilt: bool  # True when this call ran the compiler (False: loaded from the cache)
    functions: dict[str, CFunction]
    cdll: ctypes.CDLL | None = None  # the loaded library (the hand-written ``extra`` C's symbols)

    def __getitem__(self, name: str) -> CFunction:
        return self.functions[name]


def compile_source(name: str, src: str, *, cache: str | os.PathLike[str] | None = None,
                   flags: tuple[str, ...] = CFLAGS) -> tuple[Path, bool]:
    """Compile C source to ``<cache>/<name>-<hash>.so`` unless that file exists; returns (path, rebuilt)."""
    cc = compiler()
    h = source_hash(src, cc, flags)
    d = cache_dir(cache)
    so = d / f"{name}-{h}.so"
    if so.exists():
        return so, False
    with tempfile.TemporaryDirectory(dir=d, prefix=".build-") as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(src)
        tmp_so = Path(tmp) / f"{name}.so"
        cmd = [cc, *flags, "-o", str(tmp_so), str(c_file), "-lm"]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
        except (OSError, subprocess.SubprocessError) as exc:
            raise CodegenError(f"{' '.join(cmd)}: {exc}") from None
        if r.returncode != 0:
            raise CodegenError(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
        os.replace(tmp_so, so)  # atomic within one directory
    return so, True


def compile_functions(name: str, functions: list[ca.Function], *, cache: str | os.PathLike[str] | None = None,
                      flags: tuple[str, ...] = CFLAGS, extra: str = "") -> CompiledLibrary:
    """Generate C for ``functions``, compile (or reuse the cached build) and load it. ``extra``: hand-written
    C appended to the generated source (in the cache key too); its symbols through ``CompiledLibrary.cdll``."""
    so, rebuilt = compile_source(name, generate_source(name, functions) + extra, cache=cache, flags=flags)
    lib = ctypes.CDLL(str(so))
    return CompiledLibrary(so, rebuilt, {f.name(): CFunction(lib, f) for f in functions}, lib)


def nlp_dependencies_source(name: str, solver: ca.Function) -> str:
    """The C of ``solver.generate_dependencies`` (the NLP oracle and every derivative function an
    ``nlpsol`` needs), built in memory: ``generate_dependencies`` writes into the working
    directory, which a node must not change (other threads)."""
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(solver.oracle())
    for fn in solver.get_function():
        cg.add(solver.get_function(fn))
    return cg.dump()


def compile_nlp_dependencies(name: str, solver: ca.Function, *,
                             cache: str | os.PathLike[str] | None = None) -> tuple[Path, bool]:
    """The NLP's derivative functions as a cached shared library; load with
    ``casadi.nlpsol(name, "ipopt", str(path), opts)``."""
    return compile_source(name, nlp_dependencies_source(name, solver), cache=cache)


def compile_externals(name: str, functions: list[ca.Function], *,
                      cache: str | os.PathLike[str] | None = None) -> list[ca.Function] | None:
    """``functions`` as generated C loaded back with ``casadi.external`` (same signatures: they map and take
    numpy arrays as before); ``None`` without a working compiler (the caller uses CasADi's VM)."""
    try:
        so, _ = compile_source(name, generate_source(name, functions), cache=cache)
    except CodegenError:
        return None
    return [ca.external(f.name(), str(so)) for f in functions]
