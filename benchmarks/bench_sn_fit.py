"""The SN (Koopman autoencoder) fit: speed of the default solver, and candidate solvers.

``--speed`` (the default) times the default ``solver="adam"`` (minibatch Adam
with the hand-written gradient) with its default ``kernel="compiled"`` (one C
call per epoch, decision D20) against ``kernel="numpy"`` and against
``solver="adam-autograd"`` (the same algorithm through torch autograd),
measured in the same run,
at the settings of ``design_pole_placement`` at its defaults, on
``identification_data(vanderpol, seeds, 100, 200)``:

- one fit (P = 1, seed 0), the full fit for both: wall and CPU time and their
  ratio, the held-out loss and best epoch of each, and the largest difference
  of their fitted parameters (rounding only: the same algorithm);
- P = 10 fits batched (seeds 0..9), capped at ``--batched-epochs`` epochs for
  both (the old batched fit takes minutes in full): time and ratio;
- the wall time of one ``koopman_place.identify_sn(vanderpol, [0], 2, DesignOptions())``.

``--quality`` compares a candidate solver with the default on the SN
controller's evaluation error instead. For each (system, seed) it fits one
autoencoder (P = 1) with ``--old`` (default ``solver="adam"``) and with
``--new`` (by default ``solver="segments"``), on the same data
``plant.random_control_data(100, 200, seed)``, and reports

- the fit times (wall and CPU) and their ratio old / new, measured in the
  same run;
- the held-out loss of each fit and the epoch of its best held-out loss;
- the SN controller's evaluation error (the paper's metric, 50 runs,
  evaluation seed ``10000 + seed``) for a few Table-1 targets.

Run from the repository root, e.g.::

    python benchmarks/bench_sn_fit.py
    python benchmarks/bench_sn_fit.py --speed --batched-epochs 5
    python benchmarks/bench_sn_fit.py --quality --systems vanderpol duffing --seeds 0 1 --targets 1.0,0.2
    python benchmarks/bench_sn_fit.py --quality --new "solver='bfgs',max_epochs=500"

``--new`` and ``--old`` take ``field=value`` pairs of :class:`AutoencoderConfig`
(values as Python literals). ``--cache DIR`` keeps the old fits on disk
between runs.
"""

import argparse
import ast
import os
import pickle
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import koopman_place  # noqa: E402
import systems  # noqa: E402
from koopman_place import DesignOptions, design_many  # noqa: E402
from koopman_place.identification import (AutoencoderConfig, fit_koopman_autoencoder,  # noqa: E402
                                          identification_data)

TARGETS = [(1.0, 0.2), (0.96, 0.2)]


def _config(K, **overrides):
    """The AutoencoderConfig that design_pole_placement uses at its defaults, with overrides."""
    opts = DesignOptions()
    base = dict(K=K, hidden=opts.hidden, horizon=opts.horizon, weights=tuple(opts.loss_weights),
                max_epochs=opts.pretrain_epochs, patience=opts.pretrain_patience,
                batch_size=opts.sn_batch_size)
    base.update(overrides)
    return AutoencoderConfig(**base)


def _poles(radius, angle):
    if angle == 0:
        return [radius, radius]
    lam = radius * np.exp(1j * angle)
    return [lam, np.conj(lam)]


def _fit(Y, U, seed, config):
    t0, c0 = time.perf_counter(), time.process_time()
    fit = fit_koopman_autoencoder(Y, U, np.atleast_1d(seed), config)
    return fit, time.perf_counter() - t0, time.process_time() - c0


def _max_difference(a, b):
    tensors = lambda f: [t for layer in f.psi_layers + f.decoder_layers for t in layer] + [f.A, f.B]  # noqa: E731
    return max(float((x - y).abs().max()) for x, y in zip(tensors(a), tensors(b)))


def speed(batched_epochs):
    """The default solver and kernel against the numpy kernel and autograd: one fit, ten fits, identify_sn."""
    plant = systems.vanderpol()
    opts = DesignOptions()
    kinds = (("autograd", dict(solver="adam-autograd")), ("numpy", dict(solver="adam", kernel="numpy")),
             ("compiled", dict(solver="adam", kernel="compiled")))
    print("one fit (vanderpol, seed 0, P = 1, defaults): solver='adam-autograd', solver='adam' with "
          "kernel='numpy', and the default kernel='compiled' (D20)")
    Y, U = identification_data(plant, [0], opts.n_sequences, opts.T)
    fits = {name: _fit(Y, U, 0, _config(2, **kw)) for name, kw in kinds}
    ref, w_ref, c_ref = fits["compiled"]
    print(f"  {'':9s} {'wall s':>8s} {'cpu s':>8s} {'x compiled':>10s} {'held-out loss':>16s} "
          f"{'best epoch':>10s} {'epochs':>6s} {'max param diff':>14s}")
    for name, (f, w, c) in fits.items():
        print(f"  {name:9s} {w:8.2f} {c:8.2f} {c / c_ref:10.1f} {f.validation_loss[0]:16.12f} "
              f"{f.best_epoch[0]:10d} {f.history['train_loss'].shape[1]:6d} {_max_difference(f, ref):14.2e}")

    seeds = list(range(10))
    print(f"P = 10 fits (seeds 0..9), {batched_epochs} epochs each")
    Y, U = identification_data(plant, seeds, opts.n_sequences, opts.T)
    cap = {"max_epochs": batched_epochs}
    fits = {name: _fit(Y, U, seeds, _config(2, **kw, **cap)) for name, kw in kinds}
    ref, w_ref, c_ref = fits["compiled"]
    for name, (f, w, c) in fits.items():
        print(f"  {name:9s} wall {w:7.2f} s, cpu {c:7.2f} s ({c / c_ref:5.1f} x compiled); largest "
              f"parameter difference {_max_difference(f, ref):.2e}, held-out loss difference "
              f"{np.abs(f.validation_loss - ref.validation_loss).max():.2e}")

    held_out_loss(plant, opts)

    t0, c0 = time.perf_counter(), time.process_time()
    koopman_place.identify_sn(plant, [0], 2, DesignOptions())
    print(f"identify_sn(vanderpol, [0], 2, DesignOptions()): wall {time.perf_counter() - t0:.2f} s, "
          f"cpu {time.process_time() - c0:.2f} s")


def held_out_loss(plant, opts, repeats=300):
    """The held-out loss of one epoch: the numpy loss of whole sequences against the compiled one."""
    from koopman_place._sn_kernel import CompiledSNValue, sn_kernel
    from koopman_place._sn_solvers import _SNSequenceLoss, _theta_layout
    cfg = _config(2)
    Y, U = identification_data(plant, [0], opts.n_sequences, opts.T)
    # The held-out share of a design's data (as the fit splits it), at random parameters.
    n_val = max(1, round(cfg.validation_fraction * opts.n_sequences))
    Yva, Uva = Y[0, :n_val], U[0, :n_val]
    D, K, J, H, L = Y.shape[-1], 2, U.shape[-1], cfg.hidden, cfg.horizon
    n = sum(r * c for r, c in _theta_layout(D, K, J, H))
    theta = 0.3 * np.random.default_rng(0).standard_normal((1, n))
    lib = sn_kernel(D, K, J, H, L, cfg.weights)
    if lib is None:
        print("held-out loss: no C compiler, only the numpy loss")
        return
    losses = {"numpy": _SNSequenceLoss(Yva, Uva, L, cfg.weights, theta, D, K, J, H),
              "compiled": CompiledSNValue(lib, Yva, Uva, theta[0], L)}
    times = {}
    for name, f in losses.items():
        f()
        t0 = time.perf_counter()
        for _ in range(repeats):
            value = f()
        times[name] = ((time.perf_counter() - t0) / repeats, value)
    (t_np, v_np), (t_c, v_c) = times["numpy"], times["compiled"]
    print(f"held-out loss of {n_val} sequences (once an epoch): numpy {t_np * 1e3:.3f} ms, compiled "
          f"{t_c * 1e3:.3f} ms ({t_np / t_c:.1f} x compiled); relative difference "
          f"{abs(v_np - v_c) / abs(v_np):.1e}")


def _parse_overrides(text):
    out = {}
    for item in filter(None, (text or "").split(",")):
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--speed", action="store_true", help="time the default SN fit against the numpy kernel and autograd (default)")
    mode.add_argument("--quality", action="store_true", help="compare --new with --old on the control error")
    parser.add_argument("--batched-epochs", type=int, default=10, help="epochs of the P = 10 timing (--speed)")
    parser.add_argument("--systems", nargs="+",
                        default=["vanderpol", "fitzhugh_nagumo", "duffing", "rossler"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--targets", nargs="+", default=[f"{r},{a}" for r, a in TARGETS],
                        help="|lambda|,arg pairs")
    parser.add_argument("--new", default="solver='segments'", help="AutoencoderConfig overrides of the new fit")
    parser.add_argument("--old", default="solver='adam'", help="overrides of the old fit")
    parser.add_argument("--cache", default=None, help="folder to keep the old fits in")
    parser.add_argument("--n-runs", type=int, default=50)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if not args.quality:
        speed(args.batched_epochs)
        return
    targets = [tuple(float(x) for x in t.split(",")) for t in args.targets]
    new_over, old_over = _parse_overrides(args.new), _parse_overrides(args.old)

    rows = []
    print(f"new: {new_over or 'defaults'}; old: {old_over}")
    head = (f"{'system':16s} {'seed':>4s} {'t_old':>7s} {'t_new':>6s} {'wall x':>6s} {'cpu x':>6s} "
            f"{'val_old':>9s} {'val_new':>9s} {'ep_old':>6s} {'ep_new':>6s}  "
            + "  ".join(f"err{r:g},{a:g} old/new" for r, a in targets))
    print(head)
    for name in args.systems:
        plant = systems.SYSTEMS[name]()
        for seed in args.seeds:
            Y, U = plant.random_control_data(DesignOptions().n_sequences, DesignOptions().T, seed)
            cache = None if args.cache is None else os.path.join(
                args.cache, f"{name}_{seed}_{'_'.join(f'{k}-{v}' for k, v in sorted(old_over.items()))}.pkl")
            if cache is not None and os.path.exists(cache):
                with open(cache, "rb") as fh:
                    old, w_old, c_old = pickle.load(fh)
            else:
                old, w_old, c_old = _fit(Y, U, seed, _config(2, **old_over))
                if cache is not None:
                    os.makedirs(args.cache, exist_ok=True)
                    tmp = cache + ".tmp"
                    with open(tmp, "wb") as fh:
                        pickle.dump((old, w_old, c_old), fh)
                    os.replace(tmp, cache)
            new, w_new, c_new = _fit(Y, U, seed, _config(2, **new_over))
            errs = []
            for radius, angle in targets:
                pair = []
                for fit in (old, new):
                    (ctrl,) = design_many(plant, [(_poles(radius, angle), seed)], "sn",
                                          sn_fits={seed: fit})
                    pair.append(ctrl.evaluate(n_runs=args.n_runs, seed=10000 + seed))
                errs.append(pair)
            rows.append((name, seed, w_old, w_new, c_old, c_new, old.validation_loss[0],
                         new.validation_loss[0], errs))
            n_old = old.history["validation_loss"].shape[1]
            n_new = new.history["validation_loss"].shape[1]
            print(f"{name:16s} {seed:4d} {w_old:7.2f} {w_new:6.2f} {w_old / w_new:6.1f} "
                  f"{c_old / c_new:6.1f} {old.validation_loss[0]:9.5f} {new.validation_loss[0]:9.5f} "
                  f"{old.best_epoch[0]:3d}/{n_old:<3d} {new.best_epoch[0]:3d}/{n_new:<3d} "
                  + "  ".join(f"{o:.4f}/{n:.4f}" for o, n in errs), flush=True)
    w = np.array([(r[2], r[3], r[4], r[5]) for r in rows])
    val = np.array([(r[6], r[7]) for r in rows])
    err = np.array([r[8] for r in rows])                    # (rows, targets, 2)
    print(f"\nmedian time ratio old/new: wall {np.median(w[:, 0] / w[:, 1]):.1f}, "
          f"cpu {np.median(w[:, 2] / w[:, 3]):.1f}; median new fit: wall {np.median(w[:, 1]):.2f} s, "
          f"cpu {np.median(w[:, 3]):.2f} s")
    print(f"held-out loss new/old: median {np.median(val[:, 1] / val[:, 0]):.3f}, "
          f"new lower in {int((val[:, 1] < val[:, 0]).sum())} of {len(val)}")
    for k, (radius, angle) in enumerate(targets):
        d = err[:, k, 1] - err[:, k, 0]
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.nan
        print(f"target |l|={radius:g} arg={angle:g}: mean error old {err[:, k, 0].mean():.4f}, "
              f"new {err[:, k, 1].mean():.4f}, paired difference {d.mean():+.4f} +- {se:.4f} (SE)")


if __name__ == "__main__":
    main()
