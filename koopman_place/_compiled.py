"""Compile CasADi-generated C code into a shared library and call it without copies.

CasADi's own ``Function.__call__`` converts every numpy argument to a ``DM``
at about 50 ns per element, which is several times the cost of an RK4 step.
The training engine instead generates C code for the per-run step functions,
adds a small driver that loops over runs and time steps, compiles it once
(cached on disk, keyed by a hash of the source) and calls it through
:mod:`ctypes` on the numpy buffers directly. Without a C compiler it falls
back to CasADi's virtual machine, which gives the same numbers more slowly.
"""

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings

import casadi as ca
import numpy as np

__all__ = ["cache_dir", "compiler_available", "build_library"]

_CFLAGS = ["-O3", "-fPIC", "-shared", "-fno-fast-math"]
_c_ptr = ctypes.POINTER(ctypes.c_double)
_i_ptr = ctypes.POINTER(ctypes.c_longlong)


def cache_dir():
    """Folder of compiled libraries.

    ``$KOOPMAN_PLACE_CACHE`` if set, else ``$XDG_CACHE_HOME/koopman_place``,
    else ``~/.cache/koopman_place``; a per-user folder in the temporary
    directory when none of these is writable. Libraries are named by a hash
    of their source, so the folder can be deleted at any time.
    """
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.environ.get("KOOPMAN_PLACE_CACHE") or os.path.join(base, "koopman_place")
    try:
        os.makedirs(path, exist_ok=True)
        if os.access(path, os.W_OK):
            return path
    except OSError:
        pass
    path = os.path.join(tempfile.gettempdir(), f"koopman_place-{os.getuid()}")
    os.makedirs(path, exist_ok=True)
    return path


def _compiler():
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def compiler_available():
    """True when a C compiler is on the PATH (or in ``$CC``)."""
    return _compiler() is not None and os.environ.get("KOOPMAN_PLACE_NO_COMPILE", "") == ""


def _generate(functions):
    """C source of `functions` (CasADi), without header or main."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("kp_gen.c", {"with_header": False, "casadi_int": "long long int"})
        for f in functions:
            cg.add(f)
        # The prefix puts the file in the temporary folder; no change of the working directory.
        cg.generate(tmp + os.sep)
        with open(os.path.join(tmp, "kp_gen.c")) as fh:
            return fh.read()


def build_library(functions, driver_source):
    """Generate, compile (or reuse) and load a library of CasADi functions plus a C driver.

    Parameters
    ----------
    functions : list of casadi.Function
    driver_source : str
        C code appended to the generated code; it may call the generated functions.

    Returns
    -------
    ctypes.CDLL or None
        None when no compiler is available or compilation failed (a warning
        says why); callers then use the CasADi virtual machine.
    """
    if not compiler_available():
        return None
    source = _generate(functions) + "\n" + driver_source
    key = hashlib.sha256((source + " ".join(_CFLAGS) + sys.platform).encode()).hexdigest()[:24]
    folder = cache_dir()
    lib_path = os.path.join(folder, f"kp_{key}.so")
    if not os.path.exists(lib_path):
        fd, src_path = tempfile.mkstemp(suffix=".c", dir=folder)
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        tmp_lib = src_path[:-2] + ".so"
        try:
            subprocess.run([_compiler(), *_CFLAGS, src_path, "-o", tmp_lib, "-lm"],
                           check=True, capture_output=True, text=True)
            # Atomic, so that parallel workers never load a half-written library.
            os.replace(tmp_lib, lib_path)
        except (OSError, subprocess.CalledProcessError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            warnings.warn(f"koopman_place: compiling the fast integrator failed, falling back to "
                          f"the slower CasADi virtual machine:\n{detail[:2000]}", RuntimeWarning,
                          stacklevel=3)
            return None
        finally:
            for p in (src_path, tmp_lib):
                if os.path.exists(p):
                    os.remove(p)
    return ctypes.CDLL(lib_path)


def as_c(array, shape, name, dtype=np.float64):
    """Check that `array` is C-contiguous of `dtype` and `shape`, and return its pointer."""
    if array.dtype != dtype or not array.flags.c_contiguous or array.shape != tuple(shape):
        raise ValueError(f"{name}: expected a C-contiguous {np.dtype(dtype).name} array of shape "
                         f"{tuple(shape)}, got {array.dtype} {array.shape}")
    return array.ctypes.data_as(_i_ptr if dtype == np.int64 else _c_ptr)
