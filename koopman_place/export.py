"""Deploy a designed controller: a CasADi Function, dependency-free C code, or an ONNX graph.

Every method's deterministic policy is a ReLU MLP of the measurement
(:meth:`koopman_place.policies.PolicyBatch.layers`; the Koopman policy folds
its Ackermann gain into the last layer), followed by clipping to the plant's
input bound. The three routes evaluate exactly that map ``y (D,) -> u (J,)``
in float64, so they agree with ``ctrl(y)`` to rounding (1e-12 is tested):

- :func:`to_casadi` / :func:`save_casadi`: a ``casadi.Function`` (to compose
  with a plant model in CasADi, e.g. for closed-loop simulation or MPC).
- :func:`export_c`: ``<name>.c`` and ``<name>.h``, C99 needing only libm, with
  the entry point ``int <name>_control(const double *y, double *u)``.
- :func:`export_onnx`: an ONNX model (float64 Gemm, Relu, Max, Min), input
  ``"y"`` of shape ``(batch, D)``, output ``"u"`` of shape ``(batch, J)``;
  needs the ``export`` extra (``onnx``, ``onnxruntime`` to run it).

The functions read only ``ctrl.policy``, ``ctrl.plant``, ``ctrl.method``,
``ctrl.poles`` and ``ctrl.options``, so any controller with those attributes
works (one policy member, any D and J).
"""

import os
import re
import tempfile

import casadi as ca
import numpy as np
import torch

from ._files import write_atomic
from .nn import flatten_layers, mlp_casadi

__all__ = ["C_KEYWORDS", "ONNX_OPSET", "export_c", "export_onnx", "save_casadi", "to_casadi"]

#: Reserved words of C89 to C23 (and a few macro names of the C library) that
#: may not name the exported controller.
C_KEYWORDS = frozenset("""
auto break case char const continue default do double else enum extern float for goto if
inline int long register restrict return short signed sizeof static struct switch typedef union
unsigned void volatile while _Alignas _Alignof _Atomic _Bool _Complex _Generic _Imaginary
_Noreturn _Static_assert _Thread_local alignas alignof bool constexpr false nullptr
static_assert thread_local true typeof typeof_unqual _BitInt _Decimal32 _Decimal64 _Decimal128
asm fortran main errno assert
""".split())

_C_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

# Anything that looks like a filesystem path of the machine that generated the file.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.])(/(home|tmp|work|root|usr|var|Users|private|mnt|opt)/"
                            r"|[A-Za-z]:\\\\)")


# ------------------------------------------------------------- validation

def _check_controller(ctrl):
    for attr in ("policy", "plant", "method", "poles"):
        if not hasattr(ctrl, attr):
            raise TypeError(f"ctrl must be a designed controller (PolePlacementController), got "
                            f"{type(ctrl).__name__} without a {attr!r} attribute")
    n = ctrl.policy.n_policies
    if n != 1:
        raise ValueError(f"ctrl.policy must hold one policy, got a batch of {n}")
    return ctrl


def _numpy_layers(ctrl):
    """The policy mean as float64 numpy layers ``[(W (out, in), b (out,)), ...]``, checked."""
    plant = ctrl.plant
    with torch.no_grad():
        layers, _ = ctrl.policy.layers()
    out = [(W[0].detach().to(torch.float64).numpy().copy(),
            b[0].detach().to(torch.float64).numpy().copy()) for W, b in layers]
    D, J = plant.n_outputs, plant.n_inputs
    if out[0][0].shape[1] != D or out[-1][0].shape[0] != J:
        raise ValueError(f"the policy maps {out[0][0].shape[1]} -> {out[-1][0].shape[0]}, but the "
                         f"plant has D = {D} measurements and J = {J} inputs")
    if not all(np.isfinite(W).all() and np.isfinite(b).all() for W, b in out):
        raise ValueError("the controller's policy has non-finite parameters (an ill-conditioned "
                         "Ackermann gain?); it cannot be exported")
    return out


def _check_name(name, argument="name", c=False):
    if not isinstance(name, str):
        raise TypeError(f"{argument} must be a str, got {type(name).__name__}")
    if not _C_IDENTIFIER.match(name):
        raise ValueError(f"{argument} must be a C identifier (letters, digits, underscores, not "
                         f"starting with a digit), got {name!r}")
    if c and name in C_KEYWORDS:
        raise ValueError(f"{argument} must not be a C keyword, got {name!r}")
    return name


def _check_directory(directory):
    if not isinstance(directory, (str, os.PathLike)):
        raise TypeError(f"directory must be a str or path-like, got {type(directory).__name__}")
    directory = os.fspath(directory)
    if not os.path.exists(directory):
        raise ValueError(f"directory {directory!r} does not exist")
    if not os.path.isdir(directory):
        raise ValueError(f"directory {directory!r} is not a folder")
    return directory


def _check_path(path, argument="path"):
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{argument} must be a str or path-like, got {type(path).__name__}")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{argument} {path!r}: the folder {folder!r} does not exist")
    if os.path.isdir(path):
        raise ValueError(f"{argument} {path!r} is a folder; give a file name")
    return path


# ---------------------------------------------------------------- CasADi

def _clip(u, lo, hi):
    # np.clip order (max, then min); unbounded sides are left out.
    parts = []
    for i in range(u.size1()):
        e = u[i]
        if np.isfinite(lo[i]):
            e = ca.fmax(e, float(lo[i]))
        if np.isfinite(hi[i]):
            e = ca.fmin(e, float(hi[i]))
        parts.append(e)
    return ca.vertcat(*parts)


def to_casadi(ctrl, name="controller"):
    """The controller as a ``casadi.Function`` ``y (D,) -> u (J,)``, clipping included.

    The MLP's weights are constants of an SX graph (built by
    :func:`koopman_place.nn.mlp_casadi` from the policy's flattened layers),
    followed by the clip to ``plant.input_bounds``; it equals ``ctrl(y)`` to
    rounding.

    Parameters
    ----------
    ctrl : PolePlacementController
    name : str, default "controller"
        Name of the Function (an identifier).

    Returns
    -------
    casadi.Function
        One input ``"y"`` of shape ``(D, 1)``, one output ``"u"`` of shape ``(J, 1)``.

    Raises
    ------
    TypeError
        If `ctrl` is not a controller, or `name` not a str.
    ValueError
        If `name` is not an identifier, or the policy is not a single finite MLP
        of the plant's sizes.

    Examples
    --------
    Closed-loop simulation in CasADi: the plant's RK4 step composed with the
    controller, rolled over a horizon with ``Function.mapaccum``, matches
    ``ctrl.simulate``.

    >>> import casadi as ca, numpy as np, systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.export import to_casadi
    >>> plant = systems.vanderpol()
    >>> ctrl = design_pole_placement(plant, [0.9, 0.8], method="sl", n_sequences=5)
    >>> f = to_casadi(ctrl)
    >>> f
    Function(controller:(y[2])->(u) SXFunction)
    >>> y = np.array([0.3, -1.2])
    >>> bool(np.allclose(np.asarray(f(y)).ravel(), ctrl(y), rtol=0, atol=1e-12))
    True
    >>> x = ca.SX.sym("x", plant.n_states)
    >>> u = f(plant.output_function()(x))
    >>> step = ca.Function("step", [x], [plant.rk4_function()(x, u)])
    >>> T = 50
    >>> rollout = step.mapaccum("rollout", T - 1)        # x0 -> [x1, ..., x_{T-1}]
    >>> x0 = np.array([1.0, -0.5])
    >>> X = np.vstack([x0, np.asarray(rollout(x0)).T])    # (T, n)
    >>> _, _, X_ref = ctrl.simulate(x0[None], T=T, noise=False)
    >>> bool(np.abs(X - X_ref[0]).max() < 1e-9)
    True
    """
    _check_controller(ctrl)
    _check_name(name)
    plant = ctrl.plant
    layers = _numpy_layers(ctrl)
    sizes = (layers[0][0].shape[1],) + tuple(W.shape[0] for W, _ in layers)
    theta = flatten_layers([(torch.from_numpy(W)[None], torch.from_numpy(b)[None])
                            for W, b in layers])[0]
    y = ca.SX.sym("y", sizes[0])
    u = mlp_casadi(ca.DM(theta), sizes, y)
    lo, hi = (np.broadcast_to(np.asarray(v, dtype=np.float64), (sizes[-1],))
              for v in plant.input_bounds)
    return ca.Function(name, [y], [_clip(u, lo, hi)], ["y"], ["u"])


def save_casadi(ctrl, path, name="controller"):
    """Save :func:`to_casadi`'s Function to `path` (``Function.save``), atomically.

    Load it with ``casadi.Function.load(path)``.

    Parameters
    ----------
    ctrl : PolePlacementController
    path : str or path-like
        The file; its folder must exist.
    name : str, default "controller"

    Returns
    -------
    str
        `path`.

    Raises
    ------
    TypeError, ValueError
        As :func:`to_casadi`; ValueError also if the folder of `path` does not exist.
    OSError
        If the folder is not writable.
    """
    path = _check_path(path)
    f = to_casadi(ctrl, name)
    # Function.save writes only to a file name: save into a scratch folder, then
    # move the bytes into place atomically.
    with tempfile.TemporaryDirectory() as scratch:
        tmp = os.path.join(scratch, "function.casadi")
        f.save(tmp)
        with open(tmp, "rb") as fh:
            data = fh.read()
    return write_atomic(path, data)


# --------------------------------------------------------------------- C

def _fmt(x):
    x = float(x)
    if np.isinf(x):
        return "-inf" if x < 0 else "inf"
    return repr(x)


def _fmt_pole(p):
    p = complex(p)
    if p.imag == 0:
        return _fmt(p.real)
    return f"{_fmt(p.real)}{'+' if p.imag >= 0 else '-'}{_fmt(abs(p.imag))}j"


def _bounds_lines(lo, hi):
    lines = []
    for j, (a, b) in enumerate(zip(lo, hi)):
        if np.isfinite(a) or np.isfinite(b):
            lines.append(f"u[{j}] in [{_fmt(a)}, {_fmt(b)}]")
        else:
            lines.append(f"u[{j}] unbounded")
    return lines


def _comment_safe(text):
    # User-chosen names go into C comments: printable ASCII only, and no comment terminator.
    text = "".join(c if " " <= c <= "~" else "?" for c in str(text))
    return text.replace("*/", "* /").replace("/*", "/ *")


def _describe(ctrl):
    plant = ctrl.plant
    lo, hi = (np.broadcast_to(np.asarray(v, dtype=np.float64), (plant.n_inputs,))
              for v in plant.input_bounds)
    return {"plant": _comment_safe(plant.name), "method": _comment_safe(ctrl.method),
            "D": plant.n_outputs,
            "J": plant.n_inputs, "dt": float(plant.dt), "lo": lo, "hi": hi,
            "poles": [complex(p) for p in np.atleast_1d(ctrl.poles)]}


def _c_header(name, info, version):
    guard = f"KOOPMAN_PLACE_{name.upper()}_H"
    macro = name.upper()
    poles = ", ".join(_fmt_pole(p) for p in info["poles"])
    bounds = "\n".join(f" *   {line}" for line in _bounds_lines(info["lo"], info["hi"]))
    return f"""\
/*
 * {name}.h: a pole-placement controller exported by koopman_place {version}.
 *
 * Plant:        {info['plant']}
 * Method:       {info['method']}
 * Target poles: {poles}
 * Sample time:  dt = {_fmt(info['dt'])} s (call once per sample; hold u over the sample)
 * Sizes:        y has D = {info['D']} doubles (measurement), u has J = {info['J']} doubles (control)
 * Input bounds (u is clipped to them, as the plant applies them):
{bounds}
 *
 * int {name}_control(const double *y, double *u);
 *   Computes u = clip(mlp(y)) in double precision. Returns 0 on success,
 *   1 if y or u is NULL, 2 if an entry of y is not finite (u is not written).
 *   Reentrant: the work arrays are on the stack.
 *
 * {name}.c is C99 and needs only the C math library (link with -lm).
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define {macro}_N_Y {info['D']}
#define {macro}_N_U {info['J']}
#define {macro}_DT {_fmt(info['dt'])}

int {name}_control(const double *y, double *u);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""


def _c_source(name, info, generated, f, version):
    eval_name = f.name()
    sz = {k: max(1, int(v)) for k, v in
          (("arg", f.sz_arg()), ("res", f.sz_res()), ("iw", f.sz_iw()), ("w", f.sz_w()))}
    return f"""\
/*
 * {name}.c: a pole-placement controller exported by koopman_place {version}
 * (plant {info['plant']}, method {info['method']}); see {name}.h.
 * The evaluation code below was generated by CasADi {ca.__version__}.
 */
#include <math.h>
#include "{name}.h"

/* The generated API has parameters that a constant-weight network leaves unused. */
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wunused-parameter"
#endif

{generated.strip()}

#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif

int {name}_control(const double *y, double *u)
{{
  const casadi_real *arg[{sz['arg']}];
  casadi_real *res[{sz['res']}];
  casadi_int iw[{sz['iw']}];
  casadi_real w[{sz['w']}];
  int i;
  if (y == 0 || u == 0) return 1;
  for (i = 0; i < {info['D']}; ++i) {{
    if (!isfinite(y[i])) return 2;
  }}
  arg[0] = y;
  res[0] = u;
  return {eval_name}(arg, res, iw, w, 0) == 0 ? 0 : 3;
}}
"""


def _no_machine_details(text, what):
    # CasADi's output is the one part of the files not written here; guard against a
    # version that starts to record where it ran.
    m = _ABSOLUTE_PATH.search(text)
    if m:
        raise RuntimeError(f"the generated {what} contains an absolute path ({m.group(0)!r})")


def export_c(ctrl, directory, name="controller"):
    """Write ``<name>.c`` and ``<name>.h``: the controller in C99, needing only libm.

    The evaluation code is CasADi's code generation of :func:`to_casadi`
    (generated to a string, so nothing is written outside `directory`),
    followed by the entry point::

        int <name>_control(const double *y, double *u);   /* 0 on success */

    which reads ``y[D]`` and writes ``u[J]`` (clipped to the input bounds),
    with its work arrays on the stack. The header documents D, J, the input
    bounds, the sample time, the plant, the method and the target poles, and
    defines ``<NAME>_N_Y``, ``<NAME>_N_U`` and ``<NAME>_DT``. Both files are
    written atomically; they hold no path or machine detail.

    Parameters
    ----------
    ctrl : PolePlacementController
    directory : str or path-like
        An existing folder.
    name : str, default "controller"
        A C identifier, not a C keyword: the file names and the symbol prefix.

    Returns
    -------
    (str, str)
        Paths of the ``.c`` and ``.h`` files.

    Raises
    ------
    TypeError
        If `ctrl` is not a controller, or `directory` / `name` of the wrong type.
    ValueError
        If `directory` does not exist or is not a folder, or `name` is not a
        C identifier or is a C keyword.
    OSError
        If `directory` is not writable.

    Examples
    --------
    >>> import os, tempfile, systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.export import export_c
    >>> ctrl = design_pole_placement(systems.vanderpol(), [0.9, 0.8], method="sl", n_sequences=5)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     c_file, h_file = export_c(ctrl, folder, name="vdp")
    ...     print(os.path.basename(c_file), os.path.basename(h_file))
    vdp.c vdp.h
    """
    _check_controller(ctrl)
    directory = _check_directory(directory)
    _check_name(name, c=True)
    from . import __version__
    f = to_casadi(ctrl, name=f"{name}_eval")
    cg = ca.CodeGenerator(name, {"with_header": False, "with_export": False, "verbose": False})
    cg.add(f)
    generated = cg.dump()
    info = _describe(ctrl)
    header = _c_header(name, info, __version__)
    source = _c_source(name, info, generated, f, __version__)
    _no_machine_details(generated, "CasADi code")
    c_path = os.path.join(directory, f"{name}.c")
    h_path = os.path.join(directory, f"{name}.h")
    write_atomic(h_path, header.encode(), argument="directory")
    write_atomic(c_path, source.encode(), argument="directory")
    return c_path, h_path


# ------------------------------------------------------------------ ONNX

#: ONNX operator set of the exported graph (Gemm, Relu, Max, Min in double since then).
ONNX_OPSET = 13


def export_onnx(ctrl, path):
    """Write the controller as an ONNX model in float64, atomically.

    The graph is ``Gemm`` (+ ``Relu``) per layer, then ``Max`` / ``Min`` with
    the input bounds (left out on an unbounded side): input ``"y"`` of shape
    ``(batch, D)``, output ``"u"`` of shape ``(batch, J)``, both double, so
    onnxruntime reproduces ``ctrl(y)`` to rounding (1e-12 is tested). The
    model's metadata holds the plant, method, sample time, target poles and
    input bounds. Operator set :data:`ONNX_OPSET` (13), IR version 7.

    Needs the ``export`` extra: ``pip install koopman_place[export]``.

    Parameters
    ----------
    ctrl : PolePlacementController
    path : str or path-like
        The ``.onnx`` file; its folder must exist.

    Returns
    -------
    str
        `path`.

    Raises
    ------
    ImportError
        If ``onnx`` is not installed.
    TypeError, ValueError
        For a bad `ctrl` or `path` (missing folder, or a folder given).
    OSError
        If the folder is not writable.

    Examples
    --------
    >>> import os, tempfile, numpy as np, systems
    >>> import onnxruntime as ort
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.export import export_onnx
    >>> ctrl = design_pole_placement(systems.vanderpol(), [0.9, 0.8], method="sl", n_sequences=5)
    >>> path = export_onnx(ctrl, os.path.join(tempfile.mkdtemp(), "ctrl.onnx"))
    >>> sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    >>> y = np.random.default_rng(0).normal(size=(5, 2))
    >>> u, = sess.run(["u"], {"y": y})
    >>> bool(np.abs(u - ctrl(y)).max() < 1e-12)
    True
    """
    _check_controller(ctrl)
    path = _check_path(path)
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as exc:
        raise ImportError("export_onnx needs the 'onnx' package: pip install "
                          "koopman_place[export]") from exc
    layers = _numpy_layers(ctrl)
    info = _describe(ctrl)
    D, J = info["D"], info["J"]
    nodes, inits = [], []
    h = "y"
    for i, (W, b) in enumerate(layers):
        inits += [numpy_helper.from_array(W, f"W{i}"), numpy_helper.from_array(b, f"b{i}")]
        out = f"z{i}"
        nodes.append(helper.make_node("Gemm", [h, f"W{i}", f"b{i}"], [out], name=f"layer{i}",
                                      transB=1))
        h = out
        if i < len(layers) - 1:
            nodes.append(helper.make_node("Relu", [h], [f"h{i}"], name=f"relu{i}"))
            h = f"h{i}"
    for op, bound, arg in (("Max", info["lo"], "u_min"), ("Min", info["hi"], "u_max")):
        if np.isfinite(bound).any():
            inits.append(numpy_helper.from_array(np.asarray(bound, dtype=np.float64), arg))
            nodes.append(helper.make_node(op, [h, arg], [f"{h}_{op.lower()}"], name=f"clip_{op}"))
            h = f"{h}_{op.lower()}"
    nodes.append(helper.make_node("Identity", [h], ["u"], name="output"))
    graph = helper.make_graph(
        nodes, f"koopman_place_{info['plant']}_{info['method']}",
        [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["batch", D])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["batch", J])], inits)
    from . import __version__
    model = helper.make_model(graph, producer_name="koopman_place", producer_version=__version__,
                              opset_imports=[helper.make_opsetid("", ONNX_OPSET)])
    model.ir_version = 7
    meta = {"plant": info["plant"], "method": info["method"], "dt": _fmt(info["dt"]),
            "poles": ", ".join(_fmt_pole(p) for p in info["poles"]),
            "input_bounds": "; ".join(_bounds_lines(info["lo"], info["hi"])),
            "D": str(D), "J": str(J)}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    return write_atomic(path, model.SerializeToString())
