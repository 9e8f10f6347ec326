"""Speed and effect of pathwise (adjoint) gradients, measured side by side in one process.

Run from the repository root::

    python benchmarks/bench_pathwise.py          # SL start
    python benchmarks/bench_pathwise.py --sn     # also from an SN-pretrained policy
    python benchmarks/bench_pathwise.py --sn --lr 1e-3 3e-3

1. The compiled adjoint (backward pass of 10 closed-loop runs of 200 steps,
   K = 2 Koopman policy on Van der Pol) against the compiled forward pass
   of the same runs: ratio of median times. Also one full training step
   (forward, differentiable DMD loss, adjoint, Adam) against the forward pass.
2. One pathwise design at the defaults of PathwiseConfig on Van der Pol,
   target 0.96 e^{+-0.2i}, seed 0, from the SL-initialised Koopman policy
   (and with --sn from SN): validation error vs steps, wall time per step
   and in total, and the evaluation error of ``evaluate_policies(n_runs=50,
   seed=10000)`` before and after. Goal: one design in <= 10 s.

3. With --design: one whole ``design_pole_placement(method="pathwise")`` at
   the DesignOptions defaults (start selection included) on the same target
   and seed, and the same design with the options given by --compare
   (JSON, e.g. the previous defaults), timed in the same process; evaluation
   error of ``evaluate(n_runs=50, seed=10000)``. Goal: <= 10 s at the defaults.

Single-threaded torch; times are medians.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems
from koopman_place.dmd_loss import eigenvalue_loss
from koopman_place.engine import evaluate_policies
from koopman_place.optim import BatchedAdam
from koopman_place.pathwise import adjoint_simulator, closed_loop_torch, flatten_layers_torch
from koopman_place.pathwise_train import PathwiseConfig, koopman_policy_from_sl, train_pathwise
from koopman_place.policies import KoopmanPolicy

POLES = 0.96 * np.exp(np.array([0.2j, -0.2j]))


def _median(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_adjoint(repeats=30):
    plant = systems.vanderpol()
    policy = koopman_policy_from_sl(plant, POLES, seed=0)
    sim = adjoint_simulator(plant, policy.layer_sizes)
    rng = np.random.default_rng(0)
    N, T = 10, 200
    x0, ey = plant.sample_initial_states(N, rng), plant.measurement_noise(rng, N, T)
    theta = policy.theta()
    Y, U, X = sim.forward(x0, theta, T, None, ey)
    gY = rng.standard_normal(Y.shape)
    t_fwd = _median(lambda: sim.forward(x0, theta, T, None, ey), repeats)
    t_bwd = _median(lambda: sim.backward(X, theta, gY, None, None, ey), repeats)
    opt = BatchedAdam(list(policy.params.values()), lr=1e-12)

    def full_step():
        layers, _ = policy.layers()
        Yt, _ = closed_loop_torch(plant, flatten_layers_torch(layers), x0, T, ey=ey,
                                  layer_sizes=policy.layer_sizes)
        err, _ = eigenvalue_loss(Yt.unsqueeze(0), POLES)
        opt.zero_grad()
        err.mean().backward()
        opt.step(torch.ones(1, dtype=torch.bool))
    t_step = _median(full_step, repeats)
    print(f"[1] {N} runs x {T} steps, Van der Pol, backend {sim.backend}")
    print(f"    forward (compiled closed loop) {t_fwd * 1e3:8.2f} ms")
    print(f"    adjoint (compiled backward)    {t_bwd * 1e3:8.2f} ms   ratio adjoint/forward "
          f"{t_bwd / t_fwd:5.2f}")
    print(f"    full training step             {t_step * 1e3:8.2f} ms   ratio step/forward    "
          f"{t_step / t_fwd:5.2f}")


def _design(label, plant, policy, lr):
    before = evaluate_policies(plant, policy, POLES, n_runs=50, seed=10000).mean()
    t = time.perf_counter()
    r = train_pathwise(plant, policy, POLES, [0], PathwiseConfig(lr=lr))[0]
    wall = time.perf_counter() - t
    after = evaluate_policies(plant, policy, POLES, n_runs=50, seed=10000).mean()
    print(f"[2] {label}, lr {lr:g}: {r.stop_epoch} steps ({r.stop_reason}), best at step {r.best_epoch}, "
          f"{r.n_skipped} skipped, {wall:.2f} s total, {wall / max(r.stop_epoch, 1) * 1e3:.1f} ms/step")
    v_ep, v_err = r.history["validation_epoch"], r.history["validation_error"]
    for step in (0, 5, 10, 20, 50, 100, 150, 200):
        hit = np.flatnonzero(v_ep == step)
        if hit.size:
            print(f"    step {step:4d}  validation error {v_err[hit[0]]:.4f}")
    print(f"    evaluation (50 runs, seed 10000): before {before:.4f}  after {after:.4f}")


def bench_design(compare):
    import json

    import koopman_place
    for label, opts in (("defaults", {}), (f"with {compare}", json.loads(compare))):
        t = time.perf_counter()
        c = koopman_place.design_pole_placement(systems.vanderpol(), POLES, method="pathwise",
                                                seed=0, progress=False, **opts)
        wall = time.perf_counter() - t
        print(f"[3] pathwise design, {label}: {wall:.2f} s (start selection "
              f"{c.info['init_wall_time']:.2f} s), {c.info['stop_epoch']} steps, "
              f"evaluation {c.evaluate(n_runs=50, seed=10000):.4f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sn", action="store_true", help="also design from an SN-pretrained policy")
    ap.add_argument("--lr", type=float, nargs="+", default=[PathwiseConfig.lr],
                    help="Adam learning rates to design with (default: the PathwiseConfig default)")
    ap.add_argument("--design", action="store_true",
                    help="also time whole pathwise designs at the DesignOptions defaults")
    ap.add_argument("--compare", default='{"pathwise_backtrack": 1.5, "pathwise_lr": 0.002}',
                    help="JSON options of the second design of --design")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.design:
        bench_design(args.compare)
    bench_adjoint()
    plant = systems.vanderpol()
    for lr in args.lr:
        _design("SL start", plant, koopman_policy_from_sl(plant, POLES, seed=0), lr)
    if args.sn:
        from koopman_place.design import identify_sn
        t = time.perf_counter()
        fit = identify_sn(plant, [0], 2)
        print(f"    (SN identification {time.perf_counter() - t:.1f} s)")
        for lr in args.lr:
            _design("SN start", plant, KoopmanPolicy(fit.psi_layers, fit.A, fit.B, POLES), lr)


if __name__ == "__main__":
    main()
