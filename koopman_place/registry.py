"""The registry of design methods: one entry point per method, found by name.

:func:`koopman_place.design_pole_placement` looks a method up here. The core
registers its own (the proposed ``"koopman"`` method); the comparison
methods live in the ``baselines`` package and plug in through the
``koopman_place.methods`` entry-point group of the package metadata (or by
importing ``baselines``, which registers them too). So the core never
imports the baselines, and a user can add a method of their own with
:func:`register_method`.
"""

import dataclasses
import warnings
from importlib import metadata

__all__ = ["MethodSpec", "register_method", "get_method", "available_methods"]

_ENTRY_POINT_GROUP = "koopman_place.methods"


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A design method.

    Attributes
    ----------
    name : str
        The ``method=`` name.
    design : callable
        ``design(plant, jobs, options, *, cache) -> list of PolePlacementController``,
        one controller per ``(poles, seed)`` job; `cache` is a dict shared by
        the calls of one sweep (the SN fits, keyed by seed, under ``"sn_fits"``).
    summary : str
        One line for listings.
    needs_model : bool
        True when the method reads the plant's equations (not data-driven).
    trains : bool
        True when it runs a policy-gradient or pathwise training loop.
    single_input : bool
        True when it handles plants with one input only.
    """

    name: str
    design: object
    summary: str = ""
    needs_model: bool = False
    trains: bool = False
    single_input: bool = False


_REGISTRY = {}
_loaded_entry_points = False


def register_method(spec, *, replace=False):
    """Add a :class:`MethodSpec` to the registry (``replace=True`` to override one)."""
    if not isinstance(spec, MethodSpec):
        raise TypeError(f"spec must be a MethodSpec, got {type(spec).__name__}")
    if not callable(spec.design):
        raise TypeError(f"spec.design of method {spec.name!r} must be callable")
    if spec.name in _REGISTRY and not replace and _REGISTRY[spec.name] is not spec:
        raise ValueError(f"a method named {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def _load_entry_points():
    global _loaded_entry_points
    if _loaded_entry_points:
        return
    _loaded_entry_points = True
    for ep in metadata.entry_points(group=_ENTRY_POINT_GROUP):
        if ep.name not in _REGISTRY:
            # A broken plug-in (stale package metadata, a failing import) must
            # not take the registered methods down with it.
            try:
                register_method(ep.load())
            except Exception as exc:
                warnings.warn(f"skipping design method {ep.name!r} of the "
                              f"{_ENTRY_POINT_GROUP!r} entry points ({ep.value}): "
                              f"{type(exc).__name__}: {exc}", RuntimeWarning, stacklevel=3)


def available_methods():
    """Names of the registered methods, the paper's four first."""
    _load_entry_points()
    order = ["koopman", "sl", "sn", "rl"]
    return tuple([m for m in order if m in _REGISTRY] + sorted(set(_REGISTRY) - set(order)))


def get_method(name):
    """The :class:`MethodSpec` called `name`; ValueError listing the known ones otherwise."""
    if not isinstance(name, str):
        raise TypeError(f"method must be a str, got {type(name).__name__}")
    if name not in _REGISTRY:
        _load_entry_points()
    if name not in _REGISTRY:
        raise ValueError(f"method must be one of {available_methods()}, got {name!r}")
    return _REGISTRY[name]
