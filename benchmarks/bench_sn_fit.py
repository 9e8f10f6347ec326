"""The SN (Koopman autoencoder) fit: a candidate solver against the default minibatch Adam.

For each (system, seed) it fits one autoencoder (P = 1, the settings of
``design_pole_placement`` at its defaults) with ``AutoencoderConfig(solver="adam")``
(the default, "old") and with a candidate ("new", by default
``solver="segments"``), on the same data
``plant.random_control_data(100, 200, seed)``, and reports

- the fit times (wall and CPU) and their ratio old / new, measured in the
  same run;
- the held-out loss of each fit and the epoch of its best held-out loss;
- the SN controller's evaluation error (the paper's metric, 50 runs,
  evaluation seed ``10000 + seed``) for a few Table-1 targets.

Run from the repository root, e.g.::

    python benchmarks/bench_sn_fit.py
    python benchmarks/bench_sn_fit.py --systems vanderpol duffing --seeds 0 1 --targets 1.0,0.2
    python benchmarks/bench_sn_fit.py --new "solver='bfgs',max_epochs=500"

``--new`` and ``--old`` take ``field=value`` pairs of :class:`AutoencoderConfig`
(values as Python literals). ``--cache DIR`` keeps the old fits on disk
between runs (the old fit takes tens of seconds per seed).
"""

import argparse
import ast
import os
import pickle
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from koopman_place.design import DesignOptions, design_many  # noqa: E402
from koopman_place.identification import AutoencoderConfig, fit_koopman_autoencoder  # noqa: E402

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
    fit = fit_koopman_autoencoder(Y, U, [seed], config)
    return fit, time.perf_counter() - t0, time.process_time() - c0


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
