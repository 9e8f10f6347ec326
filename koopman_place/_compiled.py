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
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import warnings

import casadi as ca
import numpy as np

__all__ = ["cache_dir", "compiler_available", "build_library", "lane_source"]

# No contraction of a*b+c into FMA: every instruction set, and the lane code and the one-run
# code, must round alike. -march=native only widens the vectors of the lane code (dropped when
# the compiler refuses it); the libraries are cached per processor.
_CFLAGS = ["-O3", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off"]
_ARCH_FLAGS = ["-march=native"]


def _processor_id():
    """What -march=native depends on: the processor's model and feature flags."""
    info = platform.processor() + platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags", "Features")):
                    info += line
                if line.strip() == "":
                    break
    except OSError:
        pass
    return info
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


_DECL = re.compile(r"^\s*casadi_real\s+(a\d+(?:\s*,\s*a\d+)*)\s*;\s*$")
_ASSIGN = re.compile(r"^\s*(a\d+)=(.*);\s*$")
_STORE = re.compile(r"^\s*if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=(a\d+);\s*$")
_READ = re.compile(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0")
_LOCAL = re.compile(r"\ba(\d+)\b")


def lane_source(function, lanes, name):
    """C source of `function` evaluated for `lanes` independent inputs at once, or None.

    CasADi generates an SX function as straight-line code on scalar locals.
    One closed-loop step is a long chain of dependent operations, so one run
    at a time leaves the processor waiting on each result. This rewrites
    every statement as a loop over `lanes` runs (each local becomes an array),
    so that independent runs fill the pipeline and the compiler can pack
    them into vector instructions. Each lane performs exactly the operations
    of the one-run code in the same order, and FMA contraction is off, so
    the results are bitwise the same.

    The generated function is ``int name(const casadi_real** arg,
    casadi_real** res)``: input ``i`` of lane ``l`` is ``arg[i * lanes + l]``
    and output ``j`` of lane ``l`` is ``res[j * lanes + l]``; no pointer may
    be NULL. The source relies on the helpers (``casadi_sq``, ...) of the
    same function's ordinary generated code, which must be in the same file.

    Returns None when the generated code has a statement this rewriting does
    not know (the caller then keeps the one-run path).
    """
    lanes = int(lanes)
    code = _generate([function])
    start = code.find("static int casadi_f0(")
    if start < 0:
        return None
    body_start = code.index("{", start) + 1
    end = code.find("\n}\n", body_start)
    if end < 0:
        return None
    out = [f"static int {name}(const casadi_real** arg, casadi_real** res) {{"]
    for line in code[body_start:end].splitlines():
        if not line.strip():
            continue
        m = _DECL.match(line)
        if m:
            names = [v.strip() for v in m.group(1).split(",")]
            out.append("  casadi_real " + ", ".join(f"{v}[{lanes}]" for v in names) + ";")
            continue
        m = _STORE.match(line)
        if m:
            j, k, v = m.groups()
            out.append(f"  for (int l = 0; l < {lanes}; ++l) res[{j} * {lanes} + l][{k}] = {v}[l];")
            continue
        m = _ASSIGN.match(line)
        if m:
            target, expr = m.groups()
            rest = _READ.sub("", expr)
            if "arg" in rest or "res" in rest or "w[" in rest:
                return None
            expr = _READ.sub(lambda r: f"arg[{r.group(1)} * {lanes} + l][{r.group(2)}]", expr)
            expr = _LOCAL.sub(lambda r: f"a{r.group(1)}[l]", expr)
            out.append(f"  for (int l = 0; l < {lanes}; ++l) {target}[l]={expr};")
            continue
        if line.strip() == "return 0;":
            out.append("  return 0;")
            continue
        return None
    out.append("}")
    return "\n".join(out) + "\n"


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
    key = hashlib.sha256((source + " ".join(_CFLAGS + _ARCH_FLAGS) + sys.platform
                          + _processor_id()).encode()).hexdigest()[:24]
    folder = cache_dir()
    lib_path = os.path.join(folder, f"kp_{key}.so")
    if not os.path.exists(lib_path):
        fd, src_path = tempfile.mkstemp(suffix=".c", dir=folder)
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        tmp_lib = src_path[:-2] + ".so"
        try:
            try:
                subprocess.run([_compiler(), *_CFLAGS, *_ARCH_FLAGS, src_path, "-o", tmp_lib, "-lm"],
                               check=True, capture_output=True, text=True)
            except subprocess.CalledProcessError:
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
