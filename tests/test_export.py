"""Deployment routes: CasADi Function, generated C (compiled, called through ctypes), ONNX, CLI."""

import ctypes
import doctest
import getpass
import os
import re
import shutil
import socket
import stat
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

import systems
from koopman_place import design_pole_placement, export, load_controller
from koopman_place.cli import main
from koopman_place.controller import PolePlacementController
from koopman_place.nn import mlp_init
from koopman_place.policies import MLPPolicy

TOL = 1e-12
CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on this machine")
POLES = [0.9, 0.8]


def _fast(method):
    opts = {"n_sequences": 5}
    if method in ("sn", "koopman"):
        opts["pretrain_epochs"] = 2
    if method in ("koopman", "rl"):
        opts["max_epochs"] = 3
    return opts


def _two_input_plant():
    """D = 3 measurements of n = 2 states, J = 2 inputs, asymmetric and one-sided bounds."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    rhs = ca.vertcat(x[1] + u[0], -x[0] - 0.1 * x[1] ** 3 + u[1])
    out = ca.vertcat(x[0], x[1], ca.sin(x[0]))
    return systems.ControlSystem(x, u, rhs, output=out, state_bounds=(-5, 5),
                                 input_bounds=([-0.5, -np.inf], [2.0, 0.25]),
                                 initial_state=(-1, 1), name="two_input")


def _affine_controller(plant, seed=3):
    """``u = u_e - K (y - x_e)`` as a one-layer MLP policy (no hidden layer)."""
    rng = np.random.default_rng(seed)
    K = rng.normal(size=(plant.n_inputs, plant.n_outputs))
    u_e, x_e = rng.normal(size=plant.n_inputs), rng.normal(size=plant.n_outputs)
    W = torch.from_numpy(-K)[None]
    b = torch.from_numpy(u_e + K @ x_e)[None]
    return PolePlacementController(plant, "affine", [0.5, 0.4], MLPPolicy([(W, b)]))


@pytest.fixture(scope="module")
def controllers(tmp_path_factory):
    plant = systems.vanderpol()
    out = {m: design_pole_placement(plant, POLES, method=m, **_fast(m))
           for m in ("sl", "sn", "koopman", "rl")}
    path = tmp_path_factory.mktemp("saved") / "koopman.npz"
    out["koopman"].save(path)
    out["loaded"] = load_controller(path)
    two = _two_input_plant()
    out["affine_J2"] = _affine_controller(two)
    layers = mlp_init((3, 8, 2, 2), seeds=[5])
    out["mlp_J2"] = PolePlacementController(two, "rl", POLES, MLPPolicy(layers))
    return out


CASES = ["sl", "sn", "koopman", "rl", "loaded", "affine_J2", "mlp_J2"]


def _measurements(ctrl, n=64, seed=0):
    """Random measurements, a quarter of them large enough to drive u past the bounds."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(-2.5, 2.5, size=(n, ctrl.plant.n_outputs))
    y[: n // 4] *= 200.0
    return y


def _saturates(ctrl, y):
    u = ctrl(y, clip=False)
    lo, hi = ctrl.plant.input_bounds
    return bool(((u < lo) | (u > hi)).any()) and bool(((u > lo) & (u < hi)).any())


# ------------------------------------------------------------------ CasADi

@pytest.mark.parametrize("case", CASES)
def test_casadi_function_equals_controller(controllers, case):
    ctrl = controllers[case]
    f = export.to_casadi(ctrl)
    D, J = ctrl.plant.n_outputs, ctrl.plant.n_inputs
    assert f.size_in(0) == (D, 1) and f.size_out(0) == (J, 1)
    y = _measurements(ctrl)
    assert _saturates(ctrl, y)
    u = np.asarray(f.map(len(y))(y.T)).T
    np.testing.assert_allclose(u, ctrl(y), rtol=0, atol=TOL)


def test_loaded_controller_exports_the_same_function(controllers):
    y = _measurements(controllers["koopman"])
    a = np.asarray(export.to_casadi(controllers["koopman"]).map(len(y))(y.T))
    b = np.asarray(export.to_casadi(controllers["loaded"]).map(len(y))(y.T))
    np.testing.assert_array_equal(a, b)


def test_casadi_closed_loop_matches_simulate(controllers):
    ctrl = controllers["koopman"]
    plant = ctrl.plant
    f = export.to_casadi(ctrl)
    x = ca.SX.sym("x", plant.n_states)
    step = ca.Function("step", [x], [plant.rk4_function()(x, f(plant.output_function()(x)))])
    T = 60
    x0 = plant.sample_initial_states(4, seed=1)
    rollout = step.mapaccum("rollout", T - 1).map(len(x0))
    X = np.asarray(rollout(x0.T)).reshape(plant.n_states, len(x0), T - 1)
    _, _, X_ref = ctrl.simulate(x0, T=T, noise=False)
    np.testing.assert_allclose(X.transpose(1, 2, 0), X_ref[:, 1:], rtol=0, atol=1e-9)


def test_save_casadi_round_trip(controllers, tmp_path):
    ctrl = controllers["sn"]
    path = export.save_casadi(ctrl, tmp_path / "ctrl.casadi", name="vdp")
    f = ca.Function.load(str(path))
    assert f.name() == "vdp"
    y = _measurements(ctrl, n=16)
    np.testing.assert_allclose(np.asarray(f.map(16)(y.T)).T, ctrl(y), rtol=0, atol=TOL)
    assert [p.name for p in tmp_path.iterdir()] == ["ctrl.casadi"]


def test_bad_arguments(controllers, tmp_path):
    ctrl = controllers["sl"]
    with pytest.raises(TypeError, match="ctrl"):
        export.to_casadi(object())
    with pytest.raises(TypeError, match="name"):
        export.to_casadi(ctrl, name=3)
    with pytest.raises(ValueError, match="name"):
        export.to_casadi(ctrl, name="not an identifier")
    with pytest.raises(ValueError, match="directory.*does not exist"):
        export.export_c(ctrl, tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="directory.*not a folder"):
        export.export_c(ctrl, tmp_path / "file")
    with pytest.raises(TypeError, match="directory"):
        export.export_c(ctrl, 42)
    for bad in ("1abc", "has-dash", "", "x.y", "café"):
        with pytest.raises(ValueError, match="C identifier"):
            export.export_c(ctrl, tmp_path, name=bad)
    for kw in ("int", "static", "while", "main"):
        with pytest.raises(ValueError, match="C keyword"):
            export.export_c(ctrl, tmp_path, name=kw)
    with pytest.raises(ValueError, match="path.*does not exist"):
        export.save_casadi(ctrl, tmp_path / "missing" / "f.casadi")
    with pytest.raises(ValueError, match="is a folder"):
        export.export_onnx(ctrl, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else True,
                    reason="root writes into read-only folders")
def test_unwritable_folder(controllers, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        with pytest.raises(OSError, match="directory"):
            export.export_c(controllers["sl"], folder)
    finally:
        folder.chmod(stat.S_IRWXU)


def test_write_failure_is_an_oserror_naming_the_argument(controllers, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(export.tempfile, "mkstemp", refuse)
    with pytest.raises(OSError, match="directory: cannot write"):
        export.export_c(controllers["sl"], tmp_path)
    with pytest.raises(OSError, match="path: cannot write"):
        export.save_casadi(controllers["sl"], tmp_path / "f.casadi")
    assert list(tmp_path.iterdir()) == []


def test_names_in_comments_cannot_break_the_c_code(controllers, tmp_path):
    ctrl = controllers["affine_J2"]
    plant = _two_input_plant()
    plant.name = "evil */ int x; /* \u00e9"
    odd = PolePlacementController(plant, "affine */", ctrl.poles, ctrl.policy)
    _, h_file = export.export_c(odd, tmp_path, name="odd")
    header = Path(h_file).read_text()
    assert header.count("*/") == header.count("/*")
    if CC is not None:
        lib = _compile(tmp_path, "odd")
        y = _measurements(odd, n=8)
        np.testing.assert_allclose(_c_control(lib, "odd", y, 2), ctrl(y), rtol=0, atol=TOL)


# ----------------------------------------------------------------------- C

def _compile(folder, name, extra=()):
    lib = os.path.join(folder, f"lib{name}.so")
    subprocess.run([CC, "-O2", "-fPIC", "-shared", "-std=c99", "-o", lib,
                    *[os.path.join(folder, f"{n}.c") for n in (name, *extra)], "-lm"],
                   check=True, capture_output=True, text=True)
    return ctypes.CDLL(lib)


def _c_control(lib, name, y, J):
    fn = getattr(lib, f"{name}_control")
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    out = np.empty((len(y), J))
    for i, yi in enumerate(np.ascontiguousarray(y, dtype=np.float64)):
        u = np.full(J, np.nan)
        rc = fn(yi.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                u.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        assert rc == 0
        out[i] = u
    return out


@needs_cc
@pytest.mark.parametrize("case", CASES)
def test_c_code_equals_controller(controllers, case, tmp_path):
    ctrl = controllers[case]
    name = f"ctl_{case}"
    c_file, h_file = export.export_c(ctrl, tmp_path, name=name)
    assert (c_file, h_file) == (str(tmp_path / f"{name}.c"), str(tmp_path / f"{name}.h"))
    lib = _compile(tmp_path, name)
    y = _measurements(ctrl, seed=7)
    assert _saturates(ctrl, y)
    np.testing.assert_allclose(_c_control(lib, name, y, ctrl.plant.n_inputs), ctrl(y),
                               rtol=0, atol=TOL)


@needs_cc
def test_c_code_is_clean_c99_and_links_beside_another(controllers, tmp_path):
    export.export_c(controllers["koopman"], tmp_path, name="vdp")
    export.export_c(controllers["mlp_J2"], tmp_path, name="two")
    main_c = tmp_path / "main.c"
    main_c.write_text('#include "vdp.h"\n#include "two.h"\n#include <stdio.h>\n'
                      "int main(void) {\n"
                      "  double y[VDP_N_Y] = {0.5, -0.25}, u[VDP_N_U];\n"
                      "  double y2[TWO_N_Y] = {0.1, 0.2, 0.3}, u2[TWO_N_U];\n"
                      "  if (vdp_control(y, u) != 0 || two_control(y2, u2) != 0) return 1;\n"
                      '  printf("%.17g %.17g %.17g\\n", u[0], u2[0], u2[1]);\n'
                      "  return 0;\n}\n")
    flags = ["-Wall", "-Wextra", "-std=c99", "-pedantic", "-Werror"]
    for src in ("vdp.c", "two.c", "main.c"):
        r = subprocess.run([CC, *flags, "-c", src], cwd=tmp_path, capture_output=True, text=True,
                           check=False)
        assert r.returncode == 0 and r.stderr == "", r.stderr
    r = subprocess.run([CC, "-o", "prog", "vdp.o", "two.o", "main.o", "-lm"], cwd=tmp_path,
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    out = subprocess.run([str(tmp_path / "prog")], capture_output=True, text=True, check=True)
    got = np.array(out.stdout.split(), dtype=float)
    want = np.concatenate([controllers["koopman"](np.array([0.5, -0.25])),
                           controllers["mlp_J2"](np.array([0.1, 0.2, 0.3]))])
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)


@needs_cc
def test_c_return_codes(controllers, tmp_path):
    export.export_c(controllers["sl"], tmp_path, name="vdp")
    lib = _compile(tmp_path, "vdp")
    fn = lib.vdp_control
    fn.restype = ctypes.c_int
    P = ctypes.POINTER(ctypes.c_double)
    fn.argtypes = [P, P]
    u = np.array([123.0])
    up = u.ctypes.data_as(P)
    for bad in (np.array([np.nan, 0.0]), np.array([0.0, np.inf])):
        assert fn(bad.ctypes.data_as(P), up) == 2
    assert u[0] == 123.0
    assert fn(None, up) == 1
    assert fn(np.zeros(2).ctypes.data_as(P), None) == 1


def test_c_files_document_the_controller_and_hold_no_machine_detail(controllers, tmp_path):
    ctrl = controllers["koopman"]
    c_file, h_file = export.export_c(ctrl, tmp_path, name="vdp")
    header, source = Path(h_file).read_text(), Path(c_file).read_text()
    assert "int vdp_control(const double *y, double *u);" in header
    for needle in ("Plant:        vanderpol", "Method:       koopman", "dt = 0.1 s", "D = 2",
                   "J = 1", "u[0] in [-5.0, 5.0]", "Target poles: 0.9, 0.8",
                   "#define VDP_N_Y 2", "#define VDP_N_U 1", "#define VDP_DT 0.1"):
        assert needle in header, needle
    assert ctrl.plant.input_bounds[1][0] == 5.0
    assert "#include <math.h>" in source and '#include "vdp.h"' in source
    includes = set(re.findall(r"#include\s*[<\"]([^>\"]+)[>\"]", source + header))
    assert includes <= {"math.h", "vdp.h"}, includes
    forbidden = [str(tmp_path), os.getcwd(), os.path.expanduser("~"), getpass.getuser(),
                 socket.gethostname()]
    for text in (header, source):
        assert not re.search(r"(?<![\w.*])/(home|tmp|work|root|usr|var|Users)/", text)
        for word in forbidden:
            assert not re.search(rf"(?<!\w){re.escape(word)}(?!\w)", text), word
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vdp.c", "vdp.h"]


def test_c_header_lists_multi_input_bounds(controllers, tmp_path):
    _, h_file = export.export_c(controllers["affine_J2"], tmp_path, name="aff")
    header = Path(h_file).read_text()
    assert "u[0] in [-0.5, 2.0]" in header and "u[1] in [-inf, 0.25]" in header
    assert "#define AFF_N_Y 3" in header and "#define AFF_N_U 2" in header


# -------------------------------------------------------------------- ONNX

@pytest.mark.parametrize("case", CASES)
def test_onnx_equals_controller(controllers, case, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    ctrl = controllers[case]
    path = export.export_onnx(ctrl, tmp_path / "ctrl.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == ("y", "tensor(double)", ctrl.plant.n_outputs)
    assert (out.name, out.type, out.shape[1]) == ("u", "tensor(double)", ctrl.plant.n_inputs)
    y = _measurements(ctrl, seed=11)
    assert _saturates(ctrl, y)
    u, = sess.run(["u"], {"y": y})
    np.testing.assert_allclose(u, ctrl(y), rtol=0, atol=TOL)
    u1, = sess.run(["u"], {"y": y[:1]})
    np.testing.assert_allclose(u1, ctrl(y[:1]), rtol=0, atol=TOL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ctrl.onnx"]


def test_onnx_metadata(controllers, tmp_path):
    onnx = pytest.importorskip("onnx")
    path = export.export_onnx(controllers["sl"], tmp_path / "c.onnx")
    model = onnx.load(path)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["plant"] == "vanderpol" and meta["method"] == "sl" and meta["dt"] == "0.1"
    assert meta["poles"] == "0.9, 0.8" and meta["D"] == "2" and meta["J"] == "1"
    assert {o.version for o in model.opset_import} == {export.ONNX_OPSET}


# --------------------------------------------------------------------- CLI

def test_cli_export_every_route(controllers, tmp_path, capsys):
    ctrl = controllers["koopman"]
    npz = tmp_path / "ctrl.npz"
    ctrl.save(npz)
    y = _measurements(ctrl, n=8)
    assert main(["export", str(npz), "--casadi", str(tmp_path / "f.casadi"),
                 "--name", "vdp"]) == 0
    f = ca.Function.load(str(tmp_path / "f.casadi"))
    np.testing.assert_allclose(np.asarray(f.map(8)(y.T)).T, ctrl(y), rtol=0, atol=TOL)
    assert main(["export", str(npz), "--c", str(tmp_path / "c_out"), "--name", "vdp"]) == 0
    assert sorted(os.listdir(tmp_path / "c_out")) == ["vdp.c", "vdp.h"]
    printed = capsys.readouterr().out.split()
    assert printed[-2:] == [str(tmp_path / "c_out" / "vdp.c"), str(tmp_path / "c_out" / "vdp.h")]
    if CC is not None:
        lib = _compile(tmp_path / "c_out", "vdp")
        np.testing.assert_allclose(_c_control(lib, "vdp", y, 1), ctrl(y), rtol=0, atol=TOL)
    try:
        import onnx  # noqa: F401
    except ImportError:
        return
    assert main(["export", str(npz), "--onnx", str(tmp_path / "c.onnx")]) == 0
    assert (tmp_path / "c.onnx").stat().st_size > 0


def test_cli_export_errors(controllers, tmp_path, capsys):
    npz = tmp_path / "ctrl.npz"
    controllers["sl"].save(npz)
    assert main(["export", str(npz), "--c", str(tmp_path), "--name", "int"]) == 2
    assert "C keyword" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.npz"), "--onnx", str(tmp_path / "x")]) == 2
    assert "missing.npz" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", str(npz)])                       # a route is required
    with pytest.raises(SystemExit):
        main(["export", str(npz), "--c", "a", "--onnx", "b"])


def test_cli_export_a_sweep_controller(tmp_path):
    folder = os.path.join(os.path.dirname(__file__), "..", "results", "paper", "controllers")
    files = sorted(f for f in os.listdir(folder) if f.endswith(".npz")) if os.path.isdir(
        folder) else []
    if not files:
        pytest.skip("no stored sweep controllers")
    path = os.path.join(folder, files[0])
    ctrl = load_controller(path)
    assert main(["export", path, "--casadi", str(tmp_path / "f.casadi")]) == 0
    f = ca.Function.load(str(tmp_path / "f.casadi"))
    y = _measurements(ctrl, n=8)
    np.testing.assert_allclose(np.asarray(f.map(8)(y.T)).T, ctrl(y), rtol=0, atol=TOL)


# ---------------------------------------------------------------- doctests

def test_docstring_examples_run():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    try:
        import onnxruntime  # noqa: F401
        skip = ()
    except ImportError:
        skip = ("koopman_place.export.export_onnx",)
    for test in finder.find(export):
        if test.name not in skip:
            runner.run(test)
    assert runner.summarize(verbose=False).failed == 0
