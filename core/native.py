"""Native calls: CasADi functions compiled to C once, and evaluated on numpy memory without conversion.

* :func:`compile_function` — a CasADi function as generated C in a shared library of the private,
  hash-verified cache (:mod:`districtfr.core.cache`), tried with each set of compiler flags in turn;
  the function itself (CasADi's virtual machine) where no C compiler works.
* :class:`BufferFunction` — the function evaluated through CasADi's buffer interface: its inputs
  and outputs are numpy arrays that it reads and writes in place (≈ 0.2 µs a call, where CasADi's
  argument and result conversion costs ≈ 16 µs plus ≈ 10 µs per output).

The flags, in one place: :data:`NATIVE_FLAGS` (this CPU's instruction set; the cache key then
includes the CPU, see :func:`districtfr.core.cache.host_identity`), :data:`PORTABLE_FLAGS` when the
compiler rejects them.
"""
from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from districtfr.core.cache import build_shared

__all__ = ["NATIVE_FLAGS", "PORTABLE_FLAGS", "DEFAULT_FLAG_SETS", "compile_function", "BufferFunction",
           "quiet_exit_leak_reports"]

NATIVE_FLAGS = ("-O2", "-march=native")
PORTABLE_FLAGS = ("-O2",)
DEFAULT_FLAG_SETS = (NATIVE_FLAGS, PORTABLE_FLAGS)


def compile_function(fun, *, kind: str = "native", flags: Sequence[str] | None = None,
                     flag_sets: Sequence[Sequence[str]] | None = None):
    """``fun`` (a CasADi Function) as generated C, built once into a cached shared library.

    ``kind`` names the cache folder (one per user of compiled code); ``flags`` one set of compiler
    flags, or ``flag_sets`` alternatives tried in order (default :data:`DEFAULT_FLAG_SETS`). Without a
    working C compiler it returns ``fun`` itself, evaluated by CasADi's virtual machine: the same
    numbers, slower.
    """
    import casadi as ca

    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
        cg.add(fun)
        cg.generate(tmp + os.sep)
        src = (Path(tmp) / f"{fun.name()}.c").read_text()
    if flag_sets is None:
        flag_sets = DEFAULT_FLAG_SETS if flags is None else (tuple(flags),)
    for fl in flag_sets:
        lib = build_shared(kind, fun.name(), src, tuple(fl))
        if lib is not None:
            return ca.external(fun.name(), str(lib))
    return fun


class BufferFunction:
    """A CasADi function evaluated on fixed numpy memory (no argument conversion per call).

    ``inputs`` / ``outputs``: the arrays it reads and writes — given (C-contiguous float64 arrays of
    each argument's number of stored entries; views of one block of memory are fine), else zeros of
    the right size. ``shaped=True`` exposes each dense matrix output as its (rows, cols) view of the
    column-major memory CasADi writes. Use: ``f.inputs[i][:] = …; f.call()``, the results in
    ``f.outputs``, overwritten by the next call; or ``f(a, b)``, which writes its arguments into the
    first inputs and returns a copy of the first output.
    """

    def __init__(self, fun, inputs: Sequence[np.ndarray] | None = None,
                 outputs: Sequence[np.ndarray] | None = None, *, shaped: bool = False) -> None:
        self.fun = fun
        self._buf, self._eval = fun.buffer()
        self.inputs = (list(inputs) if inputs is not None
                       else [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())])
        if outputs is None:
            outputs = []
            for i in range(fun.n_out()):
                sp = fun.sparsity_out(i)
                if shaped and not sp.is_dense():
                    raise ValueError(f"{fun.name()}: output {i} must be dense")
                outputs.append(np.zeros(sp.nnz()))
        self.outputs = []
        for i, a in enumerate(outputs):
            self._buf.set_res(i, memoryview(a))
            sp = fun.sparsity_out(i)
            # column-major memory: the transpose view of a (cols, rows) C array is (rows, cols)
            self.outputs.append(a.reshape(sp.size2(), sp.size1()).T if shaped and sp.size2() > 1 else a)
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))

    def bind_outputs(self, outputs: Sequence[np.ndarray]) -> None:
        """Write the results into ``outputs`` from the next call on (flat arrays, or views of one
        block, in output order)."""
        for i, a in enumerate(outputs):
            self._buf.set_res(i, memoryview(a))
        self.outputs = list(outputs)

    def call(self) -> None:
        self._eval()

    def __call__(self, *args) -> np.ndarray:
        for dst, a in zip(self.inputs, args):
            dst[:] = a
        self._eval()
        return self.outputs[0].copy()


_QUIET_EXIT = False


def quiet_exit_leak_reports() -> None:
    """Silence the lists of "leaked" functions that nanobind extensions (proxsuite) print to stderr
    while the interpreter shuts down. They report the extension's own bookkeeping of objects that
    live until exit, after everything the project printed (a test summary, a benchmark table), and
    read like an error. Called where such a module is imported: from then on, stderr is pointed at
    the null device by the last exit handler (the exit status is unchanged)."""
    global _QUIET_EXIT
    if _QUIET_EXIT:
        return
    _QUIET_EXIT = True
    import atexit

    def _quiet() -> None:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, 2)
        os.close(fd)

    atexit.register(_quiet)
