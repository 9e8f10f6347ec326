"""Wall time of one policy-gradient epoch of a single design, against a reference in the same run.

Run from the repository root::

    python benchmarks/bench_epoch.py                 # 300 engine epochs, 3 reference epochs
    python benchmarks/bench_epoch.py --epochs 1000 --profile

One design is ``P = 1`` Koopman policy (Van der Pol, D -> 8 -> 2 then
Ackermann), 10 runs x 200 steps per epoch: rollouts, Hankel DMD rewards,
REINFORCE gradient and Adam step, validation epochs excluded. The reference
is the straightforward epoch of ``bench_engine.py`` (solve_ivp per run-step,
the torch policy called per step, a Python loop of numpy Hankel DMD, the same
loss through autograd), timed in the same process so that the ratio does not
depend on the machine's load. Target: at most 2 ms per engine epoch.
Single-threaded torch; times are medians. ``--profile`` adds a cProfile of
the engine epochs (top functions by internal time).
"""

import argparse
import cProfile
import os
import pstats
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from bench_engine import POLES, _koopman, _TorchPolicy, reference_epoch

import systems
from koopman_place.engine import TrainConfig, train_policy_gradient


def engine_epochs(plant, n_epochs, seed=0):
    """Per-epoch wall times of one design (no validation inside the timed epochs)."""
    stamps = []
    cfg = TrainConfig(max_epochs=n_epochs, patience=10**9, eval_every=10**9, progress=False)
    train_policy_gradient(plant, _koopman(1, [seed]), POLES, [seed], cfg,
                          callback=lambda info: stamps.append(time.perf_counter()))
    return np.diff(stamps)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=300, help="engine epochs timed per block")
    ap.add_argument("--reference-epochs", type=int, default=3)
    ap.add_argument("--blocks", type=int, default=3,
                    help="engine and reference measurements alternate this many times")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    plant = systems.vanderpol()
    policy = _koopman(1)
    module = _TorchPolicy(policy)
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    reference_epoch(plant, module, opt, rng)
    engine_epochs(plant, 20)                       # compile and warm up
    t_ref, t_eng = [], []
    # Alternating blocks, so that a change in the machine's load hits both.
    for _ in range(args.blocks):
        for _ in range(args.reference_epochs):
            t = time.perf_counter()
            reference_epoch(plant, module, opt, rng)
            t_ref.append(time.perf_counter() - t)
        t_eng.extend(engine_epochs(plant, args.epochs + 1))
    ref, eng = float(np.median(t_ref)), float(np.median(t_eng))
    print(f"torch {torch.__version__}, 1 thread, {os.cpu_count()} cores")
    print("one epoch of a single design: Van der Pol, P = 1 Koopman policy (D->8->2, acker), "
          "10 runs x 200 steps")
    print(f"  straightforward reference epoch: {ref * 1e3:9.1f} ms  (median of {len(t_ref)})")
    print(f"  engine epoch:                    {eng * 1e3:9.3f} ms  (median of {len(t_eng)}; "
          f"quartiles {np.percentile(t_eng, 25) * 1e3:.3f} .. {np.percentile(t_eng, 75) * 1e3:.3f})")
    print(f"  ratio reference / engine: {ref / eng:7.0f}x   (engine target <= 2 ms)")
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        engine_epochs(plant, args.epochs)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
