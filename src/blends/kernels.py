"""Compiled kernels: numba's JIT, or an ahead-of-time build of the same source.

Kernels are numba nopython functions, written once and declared with :func:`kernel` in
place of ``numba.njit(cache=True)``. Entry kernels, the ones Python calls on a command's
path, also declare their signatures. Nothing of numba is imported until a kernel is
called. Then one of two things happens.

* **AOT.** The extension module built from the current kernel sources may be in the
  cache (``~/.cache/blends/aot/<key>/``). Then Python's calls of the entry kernels go to
  it, and the process never imports numba. Nor does it run numba's typing registries,
  import the scipy.linalg numba loads for its BLAS, or load a JIT cache: about 2 s of
  every command. When the module is absent, the first call builds it (numba.pycc, in a
  subprocess, about a minute once per source version), under a file lock so that
  parallel workers build it once. A failed build is remembered and not retried.
* **JIT.** In every other case every kernel becomes ``numba.njit(cache=True)`` of its
  function, and the module globals are rebound so that kernels calling kernels compile as
  before. The cases: ``BLENDS_KERNELS=jit``, ``NUMBA_DISABLE_JIT=1`` (the plain-numpy
  twin), a failed build, a call whose arguments differ from the declared types, or a
  non-entry kernel called from Python (as the tests do).

Both caches are keyed by a hash of every kernel source file (numba alone checks only
each function's own file, so a caller would keep the old code of a callee edited in
another). The AOT key also holds the numba, numpy and Python versions and the CPU (the
module is built for this CPU's instruction set, as the JIT compiles, so a home folder
shared by machines of different CPUs holds one build for each).

Signatures are written in a notation of this module, ``"f8:1, i8, b1:1 -> (f8:2, i8)"``:
``f8``/``i8``/``b1``/``u1`` float64, int64, bool, uint8; ``:n`` a C-contiguous array of n
dimensions (``:nr`` read-only); ``i8*15`` a tuple of 15 int64. Numba's AOT functions do no
checking of their own (a float32 array where float64 is declared crashes the process), so
every call is checked against it here and goes to the JIT when it does not match.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import subprocess
import sys
from pathlib import Path

# Every module holding kernels (the cache key and the AOT build cover all of them).
KERNEL_MODULES = (
    "blends.navigation.earth",
    "blends.navigation.mechanization",
    "blends.navigation.error_model",
    "blends.navigation.fix_jumps",
    "blends.navigation.measurements",
    "blends.navigation.engine",
    "blends.navigation.smoother_kernels",
    "blends.evaluation.trajectory_io",
    "blends.data.sensors",
)
MODE_ENV = "BLENDS_KERNELS"  # "auto" (default), "jit" or "aot" (AOT or an error)
_AOT_NAME = "_blends_kernels_aot"
_FAILED = "FAILED"
_BUILD_TIMEOUT_S = 1800

_registry: list[Kernel] = []
_jit_active = False
_aot_state: dict = {}  # "module": the AOT module, or None once it is known unusable


_DTYPES = {"f8": "float64", "i8": "int64", "b1": "bool", "u1": "uint8"}


class Signature:
    """One declared signature (see the module docstring): numba's text and a checker."""

    def __init__(self, text: str):
        args, sep, ret = text.partition("->")
        if not sep:
            raise ValueError(f"kernel signature {text!r}: expected 'ARGS -> RESULT'")
        self.args = [_parse(a) for a in args.split(",") if a.strip()]
        ret = ret.strip()
        if ret.startswith("("):
            parts = [_numba_type(_parse(r)) for r in ret.strip("()").split(",") if r.strip()]
            self.numba_return = f"Tuple(({', '.join(parts)},))"
        else:
            self.numba_return = _numba_type(_parse(ret))

    @property
    def numba(self) -> str:
        return f"{self.numba_return}({', '.join(_numba_type(a) for a in self.args)})"

    def matches(self, values) -> bool:
        return len(values) == len(self.args) and all(
            _matches(spec, v) for spec, v in zip(self.args, values, strict=False))


def _parse(token: str) -> tuple:
    """(dtype name, ndim or None, read-only, tuple count or None)."""
    token = token.strip()
    code, _, count = token.partition("*")
    code, _, dims = code.partition(":")
    readonly = dims.endswith("r")
    if code not in _DTYPES or (dims and not dims.rstrip("r").isdigit()) or (
            count and not count.isdigit()):
        raise ValueError(f"kernel signature: cannot read {token!r}")
    return (_DTYPES[code], int(dims.rstrip("r")) if dims else None, readonly,
            int(count) if count else None)


def _numba_type(spec: tuple) -> str:
    dtype, ndim, readonly, count = spec
    if count is not None:
        return f"UniTuple({dtype}, {count})"
    if ndim is None:
        return dtype
    if readonly:
        return f"Array({dtype}, {ndim}, 'C', True)"
    return f"{dtype}[{', '.join([':'] * (ndim - 1) + ['::1'])}]"


def _matches(spec: tuple, value) -> bool:
    import numpy as np

    dtype, ndim, readonly, count = spec
    if count is not None:
        return (isinstance(value, tuple) and len(value) == count
                and all(_matches((dtype, None, False, None), v) for v in value))
    if ndim is None:
        if isinstance(value, (bool, np.bool_)):
            return dtype == "bool"
        if dtype == "int64":
            return isinstance(value, (int, np.integer))
        return dtype == "float64" and isinstance(value, (int, float, np.integer, np.floating))
    return (isinstance(value, np.ndarray) and value.dtype == np.dtype(dtype)
            and value.ndim == ndim and value.flags.c_contiguous and value.flags.aligned
            and (readonly or value.flags.writeable))


class KernelBuildError(RuntimeError):
    """The AOT module could not be built (only raised with ``BLENDS_KERNELS=aot``)."""


class Kernel:
    """A kernel before numba sees it: calls go to the AOT module or to numba's JIT."""

    def __init__(self, func, signatures: tuple[str, ...]):
        functools.update_wrapper(self, func)
        self.py_func = func
        self.signatures = tuple(Signature(s) for s in signatures)
        self._target = None

    @property
    def export_names(self) -> list[str]:
        stem = f"{self.py_func.__module__.rsplit('.', 1)[-1]}__{self.py_func.__name__}"
        return [f"{stem}__{i}" for i in range(len(self.signatures))]

    def __call__(self, *args):
        target = self._target
        if target is None:
            target = self._target = _bind(self)
        return target(*args)


def kernel(func=None, *, signatures: tuple[str, ...] = ()):
    """Declare a kernel: ``@kernel``, or ``@kernel(signatures=(...))`` for an entry kernel
    (in this module's notation, e.g. ``"f8:1, f8:2 -> f8:2"``)."""
    def declare(f):
        k = Kernel(f, tuple(signatures))
        _registry.append(k)
        if _jit_active:  # a module imported after the switch: numba's function at once
            return _jit_one(k)
        return k
    return declare(func) if func is not None else declare


def _mode() -> str:
    if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return "jit"
    mode = os.environ.get(MODE_ENV, "auto").strip().lower() or "auto"
    if mode not in ("auto", "jit", "aot"):
        raise ValueError(f"{MODE_ENV}={mode!r}: expected 'auto', 'jit' or 'aot'")
    return mode


def _bind(k: Kernel):
    """The callable that serves ``k`` from now on."""
    if k.signatures and not _jit_active and _mode() != "jit":
        module = aot_module()
        if module is not None:
            compiled = [(sig, getattr(module, n))
                        for sig, n in zip(k.signatures, k.export_names, strict=True)]
            return functools.partial(_call_aot, k, compiled)
    jit_all()
    return k._target


def _call_aot(k: Kernel, compiled, *args):
    for sig, f in compiled:
        if sig.matches(args):
            return f(*args)
    jit_all()  # argument types other than those exported
    return k._target(*args)


# ---------------------------------------------------------------------- JIT


def _source_files() -> list[Path]:
    root = Path(__file__).parent
    names = [m.split(".", 1)[1].replace(".", "/") + ".py" for m in KERNEL_MODULES]
    return [root / n for n in names]


def source_digest() -> str:
    """Hash of every kernel source file."""
    digest = hashlib.sha256()
    for path in _source_files():
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "blends"


def jit_cache_dir() -> Path:
    return cache_root() / "numba" / source_digest()


def _jit_one(k: Kernel):
    import numba

    dispatcher = numba.njit(cache=True)(k.py_func)
    k._target = dispatcher
    return dispatcher


def jit_all() -> None:
    """Switch every kernel to numba's JIT (imports numba; compiles lazily, cached)."""
    global _jit_active
    if _jit_active:
        return
    import numba

    if not os.environ.get("NUMBA_CACHE_DIR"):  # a user's own cache folder wins
        numba.config.CACHE_DIR = str(jit_cache_dir())
    for k in _registry:
        _jit_one(k)
    # Kernels find their callees in their module's globals when numba compiles them.
    by_wrapper = {id(k): k._target for k in _registry}
    for name in {k.py_func.__module__ for k in _registry}:
        namespace = sys.modules[name].__dict__
        for key, value in list(namespace.items()):
            if isinstance(value, Kernel):
                namespace[key] = by_wrapper[id(value)]
    _jit_active = True


# ---------------------------------------------------------------------- AOT


def _cpu_identity() -> str:
    """The CPU model and instruction-set flags (Linux), else what platform knows."""
    with contextlib.suppress(OSError):
        lines = Path("/proc/cpuinfo").read_text(errors="replace").splitlines()
        keys = ("model name", "flags", "Features", "CPU part")
        return "|".join(dict.fromkeys(x for x in lines if x.split(":")[0].strip() in keys))
    return f"{platform.machine()}|{platform.processor()}"


def _numba_version() -> str:
    """numba's version file, read without importing numba (importlib.metadata costs
    about 25 ms of a process's start)."""
    spec = importlib.util.find_spec("numba")
    version_file = Path(spec.origin).parent / "_version.py" if spec and spec.origin else None
    if version_file is not None and version_file.exists():
        return version_file.read_text(errors="replace")
    from importlib.metadata import version

    return version("numba")


def aot_key() -> str:
    import numpy

    # this module too: the build's options and the signatures' reading live here
    versions = "|".join((_numba_version(), numpy.__version__, sys.version, _cpu_identity(),
                         source_digest(), Path(__file__).read_text()))
    return hashlib.sha256(versions.encode()).hexdigest()[:16]


def aot_dir() -> Path:
    return cache_root() / "aot" / aot_key()


def _find_extension(folder: Path) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"{_AOT_NAME}{suffix}"
        if path.exists():
            return path
    return None


def _load_extension(path: Path):
    spec = importlib.util.spec_from_file_location(_AOT_NAME, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def aot_module():
    """The AOT module of the current sources (built if absent), or None when it cannot be
    had (then the caller uses the JIT); ``BLENDS_KERNELS=aot`` raises instead."""
    if "module" in _aot_state:
        return _aot_state["module"]
    folder = aot_dir()
    module, reason = None, None
    try:
        path = _find_extension(folder)
        if path is None and not (folder / _FAILED).exists():
            path = _build_locked(folder)
        if path is not None:
            module = _load_extension(path)
        else:
            reason = (folder / _FAILED).read_text(errors="replace")[-2000:]
    except (OSError, ImportError) as exc:
        reason = f"{type(exc).__name__}: {exc}"
    if module is None and _mode() == "aot":
        raise KernelBuildError(f"the ahead-of-time kernels are not available ({folder}): "
                               f"{reason}")
    _aot_state["module"] = module
    return module


def aot_ready() -> bool:
    """Whether the entry kernels are served by the AOT module (loaded, or built, here), so
    that their first calls compile nothing."""
    return not _jit_active and _mode() != "jit" and aot_module() is not None


@contextlib.contextmanager
def _locked(folder: Path):
    import fcntl

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _build_locked(folder: Path) -> Path | None:
    """Build the AOT module into ``folder`` unless another process did while we waited;
    records a failure in ``folder/FAILED``."""
    with _locked(folder):
        path = _find_extension(folder)
        if path is not None or (folder / _FAILED).exists():
            return path
        print("blends: compiling the navigation kernels ahead of time, once for this "
              "version (about a minute) ...", file=sys.stderr, flush=True)
        try:
            res = subprocess.run([sys.executable, "-m", "blends.kernels", str(folder)],
                                 capture_output=True, text=True, env=_build_env(),
                                 timeout=_BUILD_TIMEOUT_S)
            log, failed = res.stdout + res.stderr, res.returncode != 0
        except subprocess.TimeoutExpired:
            log, failed = f"the build took over {_BUILD_TIMEOUT_S} s", True
        path = _find_extension(folder)
        if failed or path is None:
            (folder / _FAILED).write_text(log)
            print(f"blends: the ahead-of-time build failed (see {folder / _FAILED}; delete "
                  "it to try again); using numba's JIT.", file=sys.stderr, flush=True)
            return None
        return path


def _build_env() -> dict:
    env = dict(os.environ, **{MODE_ENV: "jit"})
    env.pop("NUMBA_DISABLE_JIT", None)
    return env


def build(folder: Path) -> Path:
    """Compile every entry kernel's signatures into the AOT module in ``folder`` (run in
    a process of its own: it imports and uses numba)."""
    import importlib
    import tempfile
    import warnings

    for name in KERNEL_MODULES:
        importlib.import_module(name)
    jit_all()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending-deprecation notice
        import llvmlite.binding as llvm
        from numba.pycc import CC

        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            cc = CC(_AOT_NAME)
            cc.output_dir = tmp
            cc.target_cpu = llvm.get_host_cpu_name()  # pycc's default is a generic CPU
            cc.verbose = False
            for k in _registry:
                for export, sig in zip(k.export_names, k.signatures, strict=True):
                    cc.export(export, sig.numba)(k.py_func)
            cc.compile()
            built = _find_extension(Path(tmp))
            if built is None:
                raise KernelBuildError(f"numba.pycc wrote no extension into {tmp}")
            target = folder / built.name
            os.replace(built, target)  # atomic: a reader sees all of it or nothing
    return target


if __name__ == "__main__":
    # run as a script this file is a second module: build with the package's registry
    from blends.kernels import build as _build

    _build(Path(sys.argv[1]))
