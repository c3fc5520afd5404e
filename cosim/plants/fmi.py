"""One co-simulation instance of any FMI 2.0 or 3.0 FMU through fmpy, and the checks before its
native code is loaded: what the plant adapter needs of an FMU that is not about the plant.

:class:`FMUInstance` walks the FMI lifecycle in one order (FMI 2.0 §4.2.4; FMI 3.0 has no
setupExperiment and enters initialization with t0)::

    instantiate → setupExperiment(t0) → set parameters and start values
    → enterInitializationMode → exitInitializationMode → (set inputs → doStep)… → terminate → freeInstance

:func:`read_checked` checks the archive's entry names and runs fmpy's validation (cached by the
archive's sha256); :func:`extract_checked` extracts within limits and verifies the recorded binary
hashes (:mod:`districtfr.cosim.plants.archive`).
"""
from __future__ import annotations

import ctypes
import itertools
import os
import re
import shutil
import warnings
import weakref
import zipfile
from pathlib import Path
from typing import Mapping

from districtfr.core.errors import DistrictfrError, InputError
from districtfr.cosim.plants.archive import FMUArchiveError, entry_problem, safe_extract, verify_checksums

__all__ = ["FMUInterfaceError", "FMUStepError", "FMUInstance", "read_checked", "extract_checked"]

# Log categories of FMU status messages, as the FMI standard names them (FMI 2.0 §2.2.4).
_STATUS_CATEGORIES = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal")

# FMU log messages. The FMI logger is variadic, which ctypes cannot receive; fmpy's native proxy
# (fmpy.logging.addLoggerProxy) formats the message and forwards it to ONE process-wide Python
# logger — the one registered last. A per-instance Python logger would leave that global pointing
# at freed memory once the instance is gone (and the next FMU message anywhere in the process
# crashes it). So there is one logger for the life of the process; it routes each message to its
# plant through the instance's componentEnvironment id, and prints messages of other FMUs as
# fmpy's default logger does.
_ENV_IDS = itertools.count(1)
_PLANTS: dict[int, "weakref.ref[FMUInstance]"] = {}
_DISPATCH = None


def _route(env, instance, status, category, message) -> None:
    ref = _PLANTS.get(int(env or 0))
    plant = ref() if ref is not None else None
    if plant is None:
        from fmpy.fmi1 import printLogMessage
        printLogMessage(env, instance, status, category, message)
    else:
        plant._on_log(status, category, message)


def _dispatch_logger():
    global _DISPATCH
    if _DISPATCH is None:
        from fmpy.fmi2 import fmi2CallbackLoggerTYPE
        _DISPATCH = fmi2CallbackLoggerTYPE(_route)  # module-level: never freed
    return _DISPATCH


def _add_proxy(callbacks) -> None:
    try:
        from fmpy.logging import addLoggerProxy
    except Exception:  # no native proxy on this platform: messages arrive unformatted
        return
    addLoggerProxy(ctypes.byref(callbacks))


def _load_problem(inst: "FMUInstance", exc: Exception) -> str:
    """One line naming the binary, what went wrong loading it, and what to do."""
    import fmpy
    platform = fmpy.platform_tuple if inst.fmi_version == 3 else fmpy.platform
    binary = f"binaries/{platform}/{inst.model_identifier}{fmpy.sharedLibraryExtension}"
    present = Path(inst.unzipdir or "", binary).is_file()
    if not present:
        found = sorted(p.name for p in Path(inst.unzipdir or "", "binaries").glob("*"))
        return (f"no binary for this platform: {binary} is missing (binaries for: "
                f"{', '.join(found) or 'none'}); build the FMU for {platform} (fmpy compile, "
                f"or cosim fmu build for the plant)")
    return (f"the binary {binary} cannot be loaded ({exc}); it is corrupt, truncated or built "
            f"for another platform: rebuild the FMU for {platform}")


class FMUInterfaceError(InputError):
    """The FMU cannot serve as the plant; the message lists every problem found, one per line."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        super().__init__(f"{path}: FMU does not fit the plant interface ({len(problems)} problem(s)):\n  - "
                         + "\n  - ".join(problems), problems=problems, source=str(path))


class FMUStepError(DistrictfrError, RuntimeError):
    """An FMI call failed during the run (e.g. ``fmi2DoStep`` returned fmi2Error on a NaN input)."""


class FMUInstance:
    """One co-simulation instance of any FMI 2.0 or 3.0 FMU, through fmpy: what the plant adapter
    needs of an FMU that is not about the plant — loading, lifecycle, logging, real values, steps,
    state save and restore — so that it can be exercised with any FMU (e.g. the Reference FMUs).

    ``open(path)`` checks and extracts the archive (:mod:`districtfr.cosim.plants.archive`) and reads its model
    description; :meth:`start` instantiates and initializes (parameters and start values set in
    between), :meth:`set_real`/:meth:`get_real`/:meth:`do_step` are the per-step calls (ctypes
    arrays, no per-call allocation), :meth:`get_state`/:meth:`set_state` save and restore the
    complete FMU state (serialized bytes). A failing FMI call raises :class:`FMUStepError` with the
    FMU's last log messages; loading and instantiation failures raise :class:`FMUInterfaceError`
    naming the FMU and what to do. Messages the FMU logs are in :attr:`log`; its warnings are
    shown once per kind as ``RuntimeWarning``.
    """

    def __init__(self, path, model_description, unzipdir: str, *, instance_name: str = "instance") -> None:
        self.path = Path(path)
        self.model_description = md = model_description
        self.fmi_version = 3 if str(md.fmiVersion) == "3.0" else 2
        self._v3 = self.fmi_version == 3
        self.unzipdir = unzipdir
        self.instance_name = instance_name
        cs = md.coSimulation
        self.model_identifier = cs.modelIdentifier
        self.guid = md.guid
        self.can_get_set_state = bool(cs.canGetAndSetFMUstate)
        self.can_serialize_state = bool(cs.canSerializeFMUstate)
        self.log: list[str] = []
        self._n_logged = 0               # messages ever logged (the list keeps the last 1000)
        self._warned: set[str] = set()   # kinds of FMU warning already shown (see _on_log)
        self._status_categories = [c.name for c in (md.logCategories or []) if c.name in _STATUS_CATEGORIES]
        self._fmu = None
        self._instantiated = self._initialized = False
        self._env_id = next(_ENV_IDS)
        _PLANTS[self._env_id] = weakref.ref(self)
        if self._v3:
            self._log3 = _logger3(self._env_id)
            # fmi3DoStep's four output arguments, passed by reference every step
            self._ds_out = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
            self._ds_refs = tuple(ctypes.byref(o) for o in self._ds_out)
        else:
            self._callbacks = self._make_callbacks()

    @classmethod
    def open(cls, path, *, instance_name: str = "instance", allow_invalid: bool = True) -> "FMUInstance":
        """Check, validate (refused with the problems unless ``allow_invalid``) and extract the FMU."""
        path = Path(path)
        md, problems = read_checked(path)
        if problems and not allow_invalid:
            raise FMUInterfaceError(str(path), problems)
        if md.coSimulation is None:
            raise FMUInterfaceError(str(path), [f"{path}: no <CoSimulation> element"])
        return cls(path, md, extract_checked(path), instance_name=instance_name)

    # -- logging and calls ------------------------------------------------------------------------

    def _make_callbacks(self):
        from fmpy import calloc, free
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions
        cb = fmi2CallbackFunctions()
        cb.logger = _dispatch_logger()
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        cb.componentEnvironment = ctypes.c_void_p(self._env_id)
        _add_proxy(cb)
        return cb

    def _on_log(self, status: int, category: bytes | None, message: bytes | None) -> None:
        labels = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]
        label = labels[status] if 0 <= status < len(labels) else str(status)
        text = f"[{label}] {(category or b'').decode(errors='replace')}: " \
               f"{(message or b'').decode(errors='replace')}"
        self.log.append(text)
        self._n_logged += 1
        del self.log[:-1000]
        if status == 1:  # warnings (e.g. an input outside its declared range) reach the user,
            # once per kind: the message carries the value, so Python would repeat it every step
            kind = re.sub(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", "#", text)
            if kind not in self._warned:
                self._warned.add(kind)
                warnings.warn(f"{self.path.name}: {text} (further warnings like it are only logged)",
                              RuntimeWarning, stacklevel=2)

    def _call(self, what: str, fn, *args):
        from fmpy.fmi1 import FMICallException
        before = self._n_logged
        try:
            return fn(*args)
        except FMICallException as exc:
            new = min(self._n_logged - before, 5)  # what the FMU said during this call
            recent = "; ".join(self.log[-new:]) if new else "no message logged during the call"
            raise FMUStepError(f"{self.path.name}: {what} failed ({exc}); FMU log: {recent}") from None

    # -- lifecycle --------------------------------------------------------------------------------

    def _load(self):
        """The fmpy object of the FMU's binary (loaded once; errors named with what to do)."""
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave
        cls = FMU3Slave if self._v3 else FMU2Slave
        cwd = os.getcwd()
        try:
            return cls(guid=self.guid, unzipDirectory=self.unzipdir,
                       modelIdentifier=self.model_identifier, instanceName=self.instance_name)
        except Exception as exc:  # fmpy: bare Exception (no binary, or dlopen failed)
            # fmpy changes into the binary's directory to load it and does not change back when
            # loading fails; that directory is about to be deleted
            os.chdir(cwd)
            raise FMUInterfaceError(str(self.path), [f"{self.path}: {_load_problem(self, exc)}"]) from None

    def start(self, t0_s: float = 0.0, values: Mapping[int, float] | None = None,
              stop_s: float | None = None) -> None:
        """A fresh instance: (free the old one,) instantiate, set ``values`` (value reference →
        value: parameters, start values) before initialization, initialize at ``t0_s`` (with the
        stop time ``stop_s`` if given)."""
        self.free_instance()
        if self._fmu is None:
            self._fmu = self._load()
        fmu = self._fmu
        p = "fmi3" if self._v3 else "fmi2"
        try:
            if self._v3:
                self._call("fmi3InstantiateCoSimulation", fmu.instantiate, False, False, False, False,
                           self._log3)
            else:
                # the proxy's single target may have been re-pointed by other fmpy users since:
                # point it back at the process-wide router before this instance can log anything
                self._callbacks.logger = _dispatch_logger()
                _add_proxy(self._callbacks)
                self._call("fmi2Instantiate", fmu.instantiate, False, self._callbacks, False)
        except Exception as exc:  # fmpy: "Failed to instantiate ..." (NULL instance)
            recent = "; ".join(self.log[-3:]) or "the FMU logged no reason"
            raise FMUInterfaceError(str(self.path), [
                f"{self.path}: {p} instantiate returned no instance ({exc}; FMU log: {recent}); "
                f"a GUID (instantiation token) in modelDescription.xml that differs from the "
                f"binary's means the archive mixes two builds: rebuild or re-export the FMU"]) from None
        self._instantiated = True
        if self._status_categories:
            # debug logging off except the status categories the FMU declares: its warnings (an
            # input outside its range) reach the user, its per-call chatter does not
            self._call(f"{p}SetDebugLogging", fmu.setDebugLogging, True, self._status_categories)
        if not self._v3:
            self._call("fmi2SetupExperiment", fmu.setupExperiment, None, float(t0_s), stop_s)
        if values:
            set_real = fmu.setFloat64 if self._v3 else fmu.setReal
            self._call(f"{p}Set(parameters and start values)", set_real, list(values), list(values.values()))
        if self._v3:
            self._call("fmi3EnterInitializationMode", fmu.enterInitializationMode, None, float(t0_s), stop_s)
        else:
            self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        self._call(f"{p}ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True

    def free_instance(self) -> None:
        fmu = self._fmu
        if fmu is None or not self._instantiated:
            return
        if self._initialized:
            try:
                fmu.terminate()
            except Exception:
                pass  # an instance in error state may refuse to terminate; it is freed regardless
        # the FMI free-instance call directly: fmpy's freeInstance() also unloads the library, and
        # start() instantiates again from the same loaded library.
        if self._v3:
            fmu.fmi3FreeInstance(fmu.component)
        else:
            fmu.fmi2FreeInstance(fmu.component)
        self._instantiated = self._initialized = False

    def close(self) -> None:
        """Free the instance, unload the library and delete the extracted files."""
        try:
            self.free_instance()
            if self._fmu is not None:
                self._fmu.freeLibrary()
        finally:
            self._fmu = None
            _PLANTS.pop(self._env_id, None)
            if self.unzipdir:
                shutil.rmtree(self.unzipdir, ignore_errors=True)
                self.unzipdir = None

    @property
    def closed(self) -> bool:
        return self._fmu is None

    # -- values and steps -------------------------------------------------------------------------

    def set_real(self, vrs, buf, what: str = "inputs") -> None:
        """Set the reals ``buf`` (ctypes double array) at ``vrs`` (ctypes uint array of the same length)."""
        fmu, n = self._fmu, len(vrs)
        if self._v3:
            self._call(f"fmi3SetFloat64({what})", fmu.fmi3SetFloat64, fmu.component, vrs, n, buf, n)
        else:
            self._call(f"fmi2SetReal({what})", fmu.fmi2SetReal, fmu.component, vrs, n, buf)

    def get_real(self, vrs, buf) -> None:
        """Read the reals at ``vrs`` into ``buf`` (ctypes arrays of one length)."""
        fmu, n = self._fmu, len(vrs)
        if self._v3:
            self._call("fmi3GetFloat64", fmu.fmi3GetFloat64, fmu.component, vrs, n, buf, n)
        else:
            self._call("fmi2GetReal", fmu.fmi2GetReal, fmu.component, vrs, n, buf)

    def do_step(self, t_s: float, dt_s: float) -> None:
        fmu = self._fmu
        if self._v3:
            self._call(f"fmi3DoStep at t={t_s:g} s", fmu.fmi3DoStep, fmu.component, t_s, dt_s, True,
                       *self._ds_refs)
        else:
            self._call(f"fmi2DoStep at t={t_s:g} s", fmu.fmi2DoStep, fmu.component, t_s, dt_s, 1)

    def get_state(self) -> bytes | None:
        """The serialized FMU state, or None if the FMU cannot get and serialize its state."""
        if not (self.can_get_set_state and self.can_serialize_state):
            return None
        fmu, p = self._fmu, "fmi3" if self._v3 else "fmi2"
        get, free, ser = ((fmu.getFMUState, fmu.freeFMUState, fmu.serializeFMUState) if self._v3 else
                          (fmu.getFMUstate, fmu.freeFMUstate, fmu.serializeFMUstate))
        st = self._call(f"{p}GetFMUState", get)
        try:
            return bytes(self._call(f"{p}SerializeFMUState", ser, st))
        finally:
            free(st)

    def set_state(self, blob: bytes) -> None:
        """Restore a state from :meth:`get_state` (deserialize, then set it)."""
        fmu, p = self._fmu, "fmi3" if self._v3 else "fmi2"
        set_, free, deser = ((fmu.setFMUState, fmu.freeFMUState, fmu.deserializeFMUState) if self._v3 else
                             (fmu.setFMUstate, fmu.freeFMUstate, fmu.deSerializeFMUstate))
        st = self._call(f"{p}DeserializeFMUState", deser, blob)
        try:
            self._call(f"{p}SetFMUState", set_, st)
        finally:
            free(st)


def read_checked(path: Path):
    """(model description, problems): the archive's entry names checked before fmpy reads it, then
    fmpy's validation (problems prefixed "fmpy validation:", with the way out at the end)."""
    from fmpy import read_model_description
    try:
        with zipfile.ZipFile(path) as zf:
            bad = [p for p in map(entry_problem, zf.infolist()) if p]
    except (OSError, zipfile.BadZipFile) as exc:
        raise FMUInterfaceError(
            str(path), [f"{path}: cannot read the FMU: not a readable zip archive ({exc})"]) from None
    if bad:  # refused before fmpy reads anything from the archive
        raise FMUInterfaceError(str(path), [f"{path}: {p}" for p in bad])
    try:
        # validated below, so that an FMU with problems can still be loaded on request
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises bare Exceptions for unreadable archives/XML
        raise FMUInterfaceError(str(path), [f"cannot read modelDescription.xml: {exc}"]) from None
    found = _validation_problems(path)
    problems = [f"fmpy validation: {p}" for p in found]
    if found:
        problems.append("the FMU is not valid; fix or re-export it, or load it anyway with "
                        "plant.allow_invalid_fmu = true")
    return md, problems


def extract_checked(path: Path) -> str:
    """Bounded, path-checked extraction, and the recorded binary hashes verified, before any native
    code of the archive is loaded; the extraction directory."""
    try:
        unzipdir = safe_extract(path)
    except FMUArchiveError as exc:
        raise FMUInterfaceError(str(path), [f"{path}: {p}" for p in exc.problems]) from None
    broken = verify_checksums(unzipdir, str(path))
    if broken:
        shutil.rmtree(unzipdir, ignore_errors=True)
        raise FMUInterfaceError(str(path), broken)
    return unzipdir


# fmpy's FMI 3.0 logger is not variadic: each instance gets its own callback, routed by id so a
# callback outliving its instance (fmpy keeps a reference) does not keep it alive.
def _logger3(env_id: int):
    def log(env, status, category, message):
        ref = _PLANTS.get(env_id)
        plant = ref() if ref is not None else None
        if plant is not None:
            plant._on_log(status, category, message)
    return log


_VALIDATED: dict[tuple[str, int, int], list[str]] = {}


def _validation_problems(path: Path) -> list[str]:
    """``fmpy.validation.validate_fmu``'s problems (cached per file and modification time in the
    process, and on disk by the archive's sha256 and fmpy's version: validating the variable names
    takes ≈ 0.75 s, most of a warm ``prepare``)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _VALIDATED:
        _VALIDATED[key] = _validated_on_disk(path)
    return list(_VALIDATED[key])


def _validate(path: Path) -> list[str]:
    from fmpy.validation import validate_fmu
    try:
        return [str(p) for p in validate_fmu(str(path))]
    except Exception as exc:  # fmpy raises for archives it cannot read at all
        return [f"cannot be validated: {exc}"]


def _validated_on_disk(path: Path) -> list[str]:
    """:func:`_validate` through ``districtfr.core.cache`` (private, hash-recorded entries; the key is the
    archive's content and fmpy's version, so an edited FMU or another fmpy is validated afresh)."""
    import hashlib
    import json

    import fmpy

    from districtfr.core.cache import CacheError, load_data, store_data
    try:
        digest = hashlib.sha256(path.read_bytes() + f"\0fmpy {fmpy.__version__}".encode()).hexdigest()
        name = f"fmu_validation_{digest[:32]}.json"
        hit = load_data("fmu", name)
        if hit is not None:
            found = json.loads(hit.read_text(encoding="utf-8"))
            if isinstance(found, list) and all(isinstance(p, str) for p in found):
                return found
    except (CacheError, OSError, ValueError):
        return _validate(path)
    found = _validate(path)
    try:
        store_data("fmu", name, lambda fh: fh.write(json.dumps(found).encode("utf-8")))
    except (CacheError, OSError):   # (the cache is an optimization: never an error)
        pass
    return found

