"""Held-out-seed study of the pathwise design on the Table-1 rows where it trails REINFORCE.

Designs ``method`` at the paper protocol for the listed rows and seeds, batched per plant
(one ``design_many`` call), evaluates each controller as the sweep does (50 runs, evaluation
seed ``eval_seed(seed)``, "nearest" matching) and appends ``tag system |lambda| arg seed error``
records to a JSON file. The SN fits are cached per plant so that every method starts from the
same fits.

    python benchmarks/study_pathwise_rows.py --method koopman --tag reinforce --out study.json
    python benchmarks/study_pathwise_rows.py --method pathwise --tag pw-exact --out study.json
"""

import argparse
import json
import os
import pickle
import tempfile
import time

import torch

import systems
from koopman_place.design import design_many
from koopman_place.experiments.planning import eval_seed, target_poles

ROWS = {"vanderpol": [(1.0, 0.0), (0.96, 0.2)], "fitzhugh_nagumo": [(1.0, 0.0)],
        "duffing": [(1.0, 0.0), (1.0, 0.3)], "rossler": [(1.0, 0.1), (1.0, 0.3)]}


def _write(path, obj, binary=False):
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)))
    with os.fdopen(fd, "wb" if binary else "w") as f:
        pickle.dump(obj, f) if binary else json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", required=True)
    ap.add_argument("--tag", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[20, 21, 22, 23, 24])
    ap.add_argument("--systems", nargs="+", default=list(ROWS))
    ap.add_argument("--options", default="{}", help="JSON DesignOptions overrides")
    ap.add_argument("--fits", default=None, help="folder for the cached SN fits")
    ap.add_argument("--other-rows", action="store_true",
                    help="the paper's other Table-1 rows of these systems instead of ROWS")
    args = ap.parse_args()
    rows_of = ROWS
    if args.other_rows:
        from koopman_place.experiments.profiles import TARGETS
        rows_of = {name: [t for t in TARGETS if t not in ROWS[name]] for name in ROWS}
    torch.set_num_threads(1)
    options = json.loads(args.options)
    records = json.load(open(args.out)) if os.path.exists(args.out) else []
    for name in args.systems:
        plant = systems.get_system(name)
        fit_path = args.fits and os.path.join(args.fits, f"snfits_{name}.pkl")
        fits = pickle.load(open(fit_path, "rb")) if fit_path and os.path.exists(fit_path) else {}
        n_fits = len(fits)
        jobs = [(target_poles(a, g), s) for a, g in rows_of[name] for s in args.seeds]
        rows = [(a, g, s) for a, g in rows_of[name] for s in args.seeds]
        t0 = time.perf_counter()
        ctrls = design_many(plant, jobs, args.method, sn_fits=fits, **options)
        wall = time.perf_counter() - t0
        if fit_path and len(fits) > n_fits:
            _write(fit_path, fits, binary=True)
        for (a, g, s), c in zip(rows, ctrls):
            rep = c.evaluation_report(n_runs=50, seed=eval_seed(s))
            err = rep["errors"][c.options.matching]
            records.append({"tag": args.tag, "system": name, "abs": a, "arg": g, "seed": s,
                            "error": float(err.mean()), "constant": int(rep["constant"].sum()),
                            "saturated": int(rep["saturated"].sum()),
                            "init": c.info.get("init"), "wall": wall / len(jobs)})
            print(args.tag, name, a, g, s, f"{err.mean():.5f}", c.info.get("init"), flush=True)
        _write(args.out, records)


if __name__ == "__main__":
    main()
