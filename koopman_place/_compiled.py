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

__all__ = ["cache_dir", "compiler_available", "build_library", "lane_helpers", "lane_source"]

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


_ARITH = re.compile(r"^[\sa\d.eE+\-*/()]*$")
_CALL1 = re.compile(r"^casadi_(sq|fabs)\((a\d+)\)$")
_CALL2 = re.compile(r"^casadi_(fmax|fmin)\((a\d+),(a\d+)\)$")
_CMP = re.compile(r"^\((a\d+)(<|<=|>|>=|==|!=)(a\d+)\)$")
_SEL = re.compile(r"^\((a\d+)\?(a\d+):(a\d+|0)\)$")
_NOT = re.compile(r"^\(!(a\d+)\)$")
_CONST = re.compile(r"^-?casadi_(inf|nan)$")


def lane_helpers(lanes):
    """C definitions the code of :func:`lane_source` needs, for `lanes` lanes.

    ``kp_vec`` holds one double per lane (a GCC/Clang vector type);
    ``kp_vmax``/``kp_vmin`` are ``fmax``/``fmin`` as the C library computes
    them on x86-64 (``maxsd``/``minsd``: the second argument when the two
    are equal, the other one when one is NaN), lane by lane and branch-free.
    """
    lanes = int(lanes)
    return f"""
typedef double kp_vec __attribute__((vector_size({8 * lanes})));
typedef long long kp_ivec __attribute__((vector_size({8 * lanes})));
typedef double kp_uvec __attribute__((vector_size({8 * lanes}), aligned(8)));
static inline kp_vec kp_vsel(kp_ivec m, kp_vec x, kp_vec y) {{
  return (kp_vec) ((m & (kp_ivec) x) | (~m & (kp_ivec) y));
}}
static inline kp_vec kp_vmax(kp_vec x, kp_vec y) {{ return kp_vsel((x > y) | (y != y), x, y); }}
static inline kp_vec kp_vmin(kp_vec x, kp_vec y) {{ return kp_vsel((x < y) | (y != y), x, y); }}
static inline kp_vec kp_vabs(kp_vec x) {{ return (kp_vec) ((kp_ivec) x & 0x7fffffffffffffffLL); }}
static inline kp_vec kp_splat(double c) {{ kp_vec v; for (int l = 0; l < {lanes}; ++l) v[l] = c; return v; }}
/* C's 1 or 0 of a comparison or a logical not, as doubles. */
static inline kp_vec kp_vbool(kp_ivec m) {{ return (kp_vec) (m & (kp_ivec) kp_splat(1.0)); }}
"""


def lane_source(function, lanes, name, lane_major_outputs=()):
    """C source of `function` evaluated for `lanes` independent inputs at once, or None.

    CasADi generates an SX function as straight-line code on scalar locals.
    One closed-loop step is a long chain of dependent operations, so one run
    at a time leaves the processor waiting on each result. This rewrites the
    code for `lanes` runs at once: each local becomes a vector with one
    element per run, arithmetic statements become vector instructions, and
    any other statement (a library call, a comparison, a branch) runs lane by
    lane. Each lane performs exactly the operations of the one-run code in
    the same order, and FMA contraction is off, so the results are bitwise
    the same.

    The generated function is ``int name(const casadi_real** in,
    casadi_real** res)``. Input ``i`` is one lane-major buffer: its element
    ``j`` for lane ``l`` is ``in[i][j * lanes + l]``. Output ``j`` of lane
    ``l`` is written through ``res[j * lanes + l]``. No pointer may be NULL.
    The source needs :func:`lane_helpers` and the helpers (``casadi_sq``,
    ...) of the same function's ordinary generated code, earlier in the
    same file.

    Outputs listed in `lane_major_outputs` are written like the inputs
    instead: element ``k`` of lane ``l`` at ``res[j * lanes][k * lanes + l]``.

    Returns None when the generated code has a statement this rewriting does
    not know (the caller then keeps the one-run path).
    """
    lanes = int(lanes)
    lane_major = {int(j) for j in lane_major_outputs}
    code = _generate([function])
    start = code.find("static int casadi_f0(")
    if start < 0:
        return None
    body_start = code.index("{", start) + 1
    end = code.find("\n}\n", body_start)
    if end < 0:
        return None
    loop = f"for (int l = 0; l < {lanes}; ++l)"
    out = [f"static int {name}(const casadi_real** in, casadi_real** res) {{"]
    for line in code[body_start:end].splitlines():
        if not line.strip():
            continue
        m = _DECL.match(line)
        if m:
            out.append("  kp_vec " + ", ".join(v.strip() for v in m.group(1).split(",")) + ";")
            continue
        m = _STORE.match(line)
        if m:
            j, k, v = m.groups()
            if int(j) in lane_major:
                out.append(f"  *(kp_uvec*) (res[{j} * {lanes}] + {k} * {lanes}) = {v};")
            else:
                out.append(f"  {loop} res[{j} * {lanes} + l][{k}] = {v}[l];")
            continue
        m = _ASSIGN.match(line)
        if not m:
            if line.strip() == "return 0;":
                out.append("  return 0;")
                continue
            return None
        target, expr = m.groups()
        if "arg" in _READ.sub("", expr) or "res" in expr or "w[" in expr:
            return None
        vec = _READ.sub(lambda r: f"(*(const kp_uvec*) (in[{r.group(1)}] + {r.group(2)} * {lanes}))",
                        expr)
        call1, call2 = _CALL1.match(expr), _CALL2.match(expr)
        if _READ.fullmatch(expr) or _ARITH.match(_READ.sub("", expr)):
            if _LOCAL.search(expr) or _READ.search(expr):
                out.append(f"  {target}={vec};")
            else:
                out.append(f"  {target}=kp_splat({expr});")
        elif call1:
            f, x = call1.groups()
            out.append(f"  {target}=({x}*{x});" if f == "sq" else f"  {target}=kp_vabs({x});")
        elif call2:
            f, x, y = call2.groups()
            out.append(f"  {target}=kp_v{f[1:]}({x},{y});")
        elif _CMP.match(expr):
            x, op, y = _CMP.match(expr).groups()
            out.append(f"  {target}=kp_vbool({x}{op}{y});")
        elif _SEL.match(expr):
            # C takes the first branch for any nonzero condition, NaN included: so does != 0.
            cnd, x, y = _SEL.match(expr).groups()
            other = "kp_splat(0.)" if y == "0" else y
            out.append(f"  {target}=kp_vsel({cnd}!=0,{x},{other});")
        elif _NOT.match(expr):
            out.append(f"  {target}=kp_vbool({_NOT.match(expr).group(1)}==0);")
        elif _CONST.match(expr):
            out.append(f"  {target}=kp_splat({expr});")
        else:
            scalar = _READ.sub(lambda r: f"in[{r.group(1)}][{r.group(2)} * {lanes} + l]", expr)
            scalar = _LOCAL.sub(lambda r: f"a{r.group(1)}[l]", scalar)
            out.append(f"  {{ kp_vec t_; {loop} t_[l]={scalar}; {target}=t_; }}")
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


def _check_c(array, shape, name, dtype):
    if array.dtype != dtype or not array.flags.c_contiguous or array.shape != tuple(shape):
        raise ValueError(f"{name}: expected a C-contiguous {np.dtype(dtype).name} array of shape "
                         f"{tuple(shape)}, got {array.dtype} {array.shape}")


def as_c(array, shape, name, dtype=np.float64):
    """Check that `array` is C-contiguous of `dtype` and `shape`, and return its pointer."""
    _check_c(array, shape, name, dtype)
    return array.ctypes.data_as(_i_ptr if dtype == np.int64 else _c_ptr)


def as_void_p(array, shape, name, dtype=np.float64):
    """:func:`as_c` as a ``ctypes.c_void_p``: the same checks, a pointer cheaper to form."""
    _check_c(array, shape, name, dtype)
    return ctypes.c_void_p(array.ctypes.data)
