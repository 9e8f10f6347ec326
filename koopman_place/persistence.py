"""Controller files: a self-contained ``.npz`` with the policy, the model, the options and the plant.

A file holds plain arrays and one JSON document (``meta``), never pickles.
The plant is stored in full: its configuration (bounds, initial-state box,
sample time, noise, RK4 substeps, CVODES options) and its equations as
serialised CasADi functions, so that a user-defined plant is rebuilt
without the code that defined it, and a customised paper plant comes back
with its customisation. Files are written atomically: a temporary file in
the same folder, flushed, then renamed over the target.

This module knows the file format only; :func:`koopman_place.load_controller`
builds the controller from what it reads.
"""

import io
import json
import os
import zipfile

import casadi as ca
import numpy as np

from ._files import write_atomic

__all__ = ["FORMAT_VERSION", "READABLE_FORMATS", "save_controller_state", "load_controller_state", "plant_spec",
           "plant_from_spec"]

#: Version of the file layout written; files of a version not in READABLE_FORMATS are refused.
FORMAT_VERSION = 2
#: Format 1 stored a paper plant by name, variant and parameters only.
READABLE_FORMATS = (1, 2)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    return obj


def plant_spec(plant):
    """A JSON-able description of `plant` from which :func:`plant_from_spec` rebuilds it."""
    spec = {"name": plant.name, "n_states": plant.n_states, "n_inputs": plant.n_inputs,
            "n_outputs": plant.n_outputs, "dt": plant.dt, "noise_std": plant.noise_std,
            "rk4_substeps": plant.rk4_substeps,
            "state_bounds": [_bound_list(b) for b in plant.state_bounds],
            "input_bounds": [_bound_list(b) for b in plant.input_bounds],
            "initial_state": [_bound_list(b) for b in plant.initial_state],
            "integrator_options": _jsonable(plant.integrator_options),
            "rhs": plant.rhs_function().serialize(),
            "output": plant.output_function().serialize()}
    if hasattr(plant, "variant") and hasattr(plant, "parameters"):
        spec.update(variant=plant.variant, parameters=dict(plant.parameters))
    return spec


def _bound_list(b):
    # JSON has no infinity: store unbounded entries as None.
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(b, dtype=float)]


def _bound_array(values):
    return np.array([np.inf if v is None else v for v in values], dtype=float)


def _bounds(pair):
    lo, hi = (_bound_array(v) for v in pair)
    lo[np.isinf(lo)] = -np.inf
    hi[np.isinf(hi)] = np.inf
    return lo, hi


def plant_from_spec(spec):
    """Rebuild the plant that :func:`plant_spec` described."""
    import systems
    common = dict(dt=spec["dt"], noise_std=spec["noise_std"], rk4_substeps=spec["rk4_substeps"],
                  integrator_options=spec.get("integrator_options"))
    initial = _bounds(spec["initial_state"])
    if spec.get("variant") is not None and spec["name"] in systems.SYSTEMS:
        plant = systems.SYSTEMS[spec["name"]](spec["variant"], initial_state=initial, **common,
                                              **spec["parameters"])
        lo, hi = _bounds(spec["state_bounds"])
        ulo, uhi = _bounds(spec["input_bounds"])
        if (np.array_equal(lo, plant.state_bounds[0]) and np.array_equal(hi, plant.state_bounds[1])
                and np.array_equal(ulo, plant.input_bounds[0])
                and np.array_equal(uhi, plant.input_bounds[1])):
            return plant
    rhs = ca.Function.deserialize(spec["rhs"])
    out = ca.Function.deserialize(spec["output"])
    x = ca.SX.sym("x", spec["n_states"])
    u = ca.SX.sym("u", spec["n_inputs"])
    plant = systems.ControlSystem(states=x, inputs=u, rhs=rhs(x, u), output=out(x),
                                  state_bounds=_bounds(spec["state_bounds"]),
                                  input_bounds=_bounds(spec["input_bounds"]),
                                  initial_state=initial, name=spec["name"], **common)
    if spec.get("variant") is not None:
        plant.variant, plant.parameters = spec["variant"], dict(spec["parameters"])
    return plant


def _plant_from_format_1(spec, path):
    import systems
    if "variant" not in spec or spec["name"] not in systems.SYSTEMS:
        raise ValueError(f"{os.fspath(path)!r} (format 1) was designed for the user-defined system "
                         f"{spec['name']!r}, which that format does not store: pass plant= to load it")
    return systems.SYSTEMS[spec["name"]](spec["variant"], dt=spec["dt"],
                                         noise_std=spec["noise_std"], **spec["parameters"])


def _check_compatible(plant, spec, path):
    from systems import ControlSystem
    if not isinstance(plant, ControlSystem):
        raise TypeError(f"plant must be a systems.ControlSystem, got {type(plant).__name__}")
    for attr in ("n_states", "n_inputs", "n_outputs"):
        if getattr(plant, attr) != spec[attr]:
            raise ValueError(f"plant {plant.name!r} has {attr} = {getattr(plant, attr)}, but the "
                             f"controller in {os.fspath(path)!r} was designed for "
                             f"{spec['name']!r} with {attr} = {spec[attr]}")


def save_controller_state(path, state):
    """Write a controller state (see :func:`koopman_place.controller.controller_state`) to `path`."""
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"path must be a file path, got {type(path).__name__}")
    arrays = {}
    policy = state["policy"]
    for k, v in policy["params"].items():
        arrays[f"policy/{k}"] = np.asarray(v)
    if "poles" in policy:
        arrays["policy_poles"] = np.asarray(policy["poles"])
    if state["model"] is not None:
        for k, v in state["model"].items():
            arrays[f"model/{k}"] = np.asarray(v)
    if state["decoder"] is not None:
        for i, (W, b) in enumerate(state["decoder"]):
            arrays[f"decoder/{i}/W"] = np.asarray(W)
            arrays[f"decoder/{i}/b"] = np.asarray(b)
    for k, v in state["history"].items():
        arrays[f"history/{k}"] = np.asarray(v)
    meta = {"format": FORMAT_VERSION, "method": state["method"],
            "poles": [[p.real, p.imag] for p in np.asarray(state["poles"], dtype=complex)],
            "policy": {k: _jsonable(v) for k, v in policy.items() if k not in ("params", "poles")},
            "plant": plant_spec(state["plant"]), "options": _jsonable(state["options"]),
            "info": _jsonable(state["info"])}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def load_controller_state(path, plant=None):
    """Read a controller file; returns the state dict with the plant rebuilt (or checked).

    Raises
    ------
    ValueError
        If the file is missing, damaged or not a controller file, if its
        format version is not this library's, or if `plant` does not match
        the plant it was designed for.
    """
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"path must be a file path, got {type(path).__name__}")
    name = os.fspath(path)
    if isinstance(name, bytes):
        name = os.fsdecode(name)
    if plant is not None:
        from systems import ControlSystem
        if not isinstance(plant, ControlSystem):
            raise TypeError(f"plant must be a systems.ControlSystem or None, got "
                            f"{type(plant).__name__}")
    if not os.path.exists(name):
        raise ValueError(f"controller file {name!r} does not exist")
    if not os.path.isfile(name):
        raise ValueError(f"controller file {name!r} is not a file")
    try:
        with open(name, "rb") as fh:
            is_zip = fh.read(4) == b"PK\x03\x04"
        if not is_zip:
            raise ValueError("not an .npz (zip) archive")
        with np.load(name, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{name!r} is not a readable controller file (damaged, truncated or of "
                         f"another kind): {type(exc).__name__}: {exc}") from None
    if not isinstance(meta, dict) or "format" not in meta:
        raise ValueError(f"{name!r} is not a controller file: it has no format version")
    fmt = meta["format"]
    if isinstance(fmt, bool) or not isinstance(fmt, int) or fmt not in READABLE_FORMATS:
        raise ValueError(f"{name!r} has controller format {meta['format']!r}, but this version of "
                         f"koopman_place reads formats {READABLE_FORMATS}; load it with the "
                         f"version that wrote it")
    try:
        spec = meta["plant"]
        if plant is None and meta["format"] == 1:
            plant = _plant_from_format_1(spec, name)
        elif plant is None:
            plant = plant_from_spec(spec)
        elif meta["format"] > 1:
            _check_compatible(plant, spec, name)
        policy = dict(meta["policy"])
        policy["params"] = {k[len("policy/"):]: v for k, v in arrays.items()
                            if k.startswith("policy/")}
        if "policy_poles" in arrays:
            policy["poles"] = arrays["policy_poles"]
        model = {k[len("model/"):]: v for k, v in arrays.items() if k.startswith("model/")} or None
        n_dec = len([k for k in arrays if k.startswith("decoder/") and k.endswith("/W")])
        decoder = [(arrays[f"decoder/{i}/W"], arrays[f"decoder/{i}/b"])
                   for i in range(n_dec)] or None
        history = {k[len("history/"):]: v for k, v in arrays.items() if k.startswith("history/")}
        poles = np.array([complex(a, b) for a, b in meta["poles"]])
        return {"method": meta["method"], "poles": poles, "policy": policy, "model": model,
                "decoder": decoder, "history": history, "info": meta["info"],
                "options": meta["options"], "plant": plant}
    except (KeyError, TypeError, IndexError, AttributeError, RuntimeError) as exc:
        raise ValueError(f"{name!r} is a damaged controller file: missing or malformed "
                         f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:200]}") from None
    except ValueError as exc:
        if name in str(exc):
            raise
        raise ValueError(f"{name!r} is a damaged controller file: {exc}") from None
