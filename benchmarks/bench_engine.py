"""Speed of the training engine, measured side by side in one process.

Run from the repository root::

    python benchmarks/bench_engine.py                 # all three measurements
    python benchmarks/bench_engine.py --stop-runs 0   # skip the real runs of (3)

1. One epoch (rollout + Hankel DMD reward + gradient + Adam) of a K = 2
   Koopman policy on Van der Pol, 10 runs of 200 steps, against a
   straightforward reference written here: solve_ivp per run and per step,
   the torch policy called per step, a Python loop of numpy Hankel DMD, and
   the same loss. Target: at least 100x faster.
2. The engine's cost per run-step when training 60 policies at once, against
   the bare compiled integrator step over the same number of run-steps.
   Target: at most 5x.
3. The projected wall time of the full Table 1 protocol on this machine, from
   the measured per-epoch cost of each system and the mean stopping epoch of
   real runs at the paper's protocol. Target: at most 1 hour on 2 cores.

Single-threaded torch; times are medians.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch
from scipy.integrate import solve_ivp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from koopman_place.engine import TrainConfig, policy_gradient_loss, train_policy_gradient  # noqa: E402
from koopman_place.nn import mlp_init  # noqa: E402
from koopman_place.policies import KoopmanPolicy, MLPPolicy  # noqa: E402
from koopman_place.simulator import fast_simulator  # noqa: E402

LAM = 0.96 * np.exp(0.2j)
POLES = [LAM, np.conj(LAM)]
TARGETS = [1.0, np.exp(0.1j), np.exp(0.2j), np.exp(0.3j), 0.96 * np.exp(0.2j), 0.92 * np.exp(0.2j)]


def _pair(lam):
    return [lam, np.conj(lam)]


def _koopman(P, seeds=None):
    seeds = list(range(P)) if seeds is None else seeds
    psi = mlp_init((2, 8, 2), seeds)
    A = torch.tensor([[0.98, -0.2], [0.2, 0.98]], dtype=torch.float64).repeat(P, 1, 1)
    B = torch.tensor([[0.0], [0.1]], dtype=torch.float64).repeat(P, 1, 1)
    return KoopmanPolicy(psi, A, B, POLES)


def _epoch_times(plant, policy, targets, seeds, n_epochs):
    """Median wall time of one training epoch, validation epochs excluded."""
    stamps = []
    cfg = TrainConfig(max_epochs=n_epochs, patience=10**9, eval_every=10**9)
    train_policy_gradient(plant, policy, targets, seeds, cfg,
                          callback=lambda info: stamps.append(time.perf_counter()))
    return float(np.median(np.diff(stamps)))


# ----------------------------------------------------------- (1) reference
def _numpy_hankel_dmd(y, delay, rank):
    T, D = y.shape
    H = np.lib.stride_tricks.sliding_window_view(y, delay, axis=0)
    H = H.transpose(0, 2, 1).reshape(T - delay + 1, D * delay).T
    U, s, Vh = np.linalg.svd(H[:, :-1], full_matrices=False)
    A_hat = U[:, :rank].T @ H[:, 1:] @ Vh[:rank].T / s[:rank]
    return np.linalg.eigvals(A_hat)


class _TorchPolicy(torch.nn.Module):
    """The same K = 2 Koopman policy as plain torch modules, called per step."""

    def __init__(self, policy):
        super().__init__()
        self.psi = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.ReLU(),
                                       torch.nn.Linear(8, 2)).double()
        with torch.no_grad():
            for i, layer in ((0, self.psi[0]), (1, self.psi[2])):
                layer.weight.copy_(policy.params[f"psi.{i}.weight"][0])
                layer.bias.copy_(policy.params[f"psi.{i}.bias"][0])
        self.A = torch.nn.Parameter(policy.params["A"][0].detach().clone())
        self.B = torch.nn.Parameter(policy.params["B"][0].detach().clone())
        self.poles = policy.poles[0]

    def gain(self):
        from koopman_place.acker import acker
        return acker(self.A, self.B, self.poles)

    def forward(self, y, F):
        return -(self.psi(y) @ F.mT)


def reference_epoch(plant, module, opt, rng, B=10, T=200, delay=5, gamma=0.99):
    f = plant.rhs_function()
    sigma = float(np.sqrt((plant.input_bounds[1] - plant.input_bounds[0]) / 2)[0])
    F = module.gain()
    Ys, Us = [], []
    for _ in range(B):
        x = plant.sample_initial_states(1, rng)[0]
        Y, U = [], []
        for t in range(T):
            y = x + plant.noise_std * rng.standard_normal(2)
            Y.append(y)
            if t == T - 1:
                break
            with torch.no_grad():
                mean = module(torch.from_numpy(y)[None], F)[0].numpy()
            u = mean + sigma * rng.standard_normal(1)
            U.append(u)
            uc = plant.clip_input(u)
            sol = solve_ivp(lambda _, xx: np.asarray(f(xx, uc)).ravel(), (0.0, plant.dt), x,
                            rtol=1e-8, atol=1e-8)
            x = plant.clip_state(sol.y[:, -1])
        Ys.append(np.array(Y))
        Us.append(np.array(U))
    rewards = []
    for y in Ys:
        lam = _numpy_hankel_dmd(y, delay, 2)
        rewards.append(-np.mean([np.min(np.abs(p - lam)) for p in POLES]))
    Y = torch.from_numpy(np.array(Ys))[None]
    U = torch.from_numpy(np.array(Us))[None]
    r = torch.tensor([rewards], dtype=torch.float64)
    layers = [(module.psi[0].weight[None], module.psi[0].bias[None]),
              (-(F @ module.psi[2].weight)[None], -(F @ module.psi[2].bias)[None])]
    loss = policy_gradient_loss(layers, Y, U, r, torch.tensor([sigma], dtype=torch.float64), gamma)
    opt.zero_grad()
    loss.sum().backward()
    opt.step()


def bench_against_reference(n_ref, n_ours):
    plant = systems.vanderpol()
    policy = _koopman(1)
    module = _TorchPolicy(policy)
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    reference_epoch(plant, module, opt, rng)
    times = []
    for _ in range(n_ref):
        t = time.perf_counter()
        reference_epoch(plant, module, opt, rng)
        times.append(time.perf_counter() - t)
    t_ref = float(np.median(times))
    t_ours = _epoch_times(plant, policy, POLES, [0], n_ours)
    print("(1) one epoch, Van der Pol, K=2 Koopman policy, 10 runs x 200 steps")
    print(f"    reference (solve_ivp per run-step, rtol 1e-8; torch policy per step; numpy DMD loop): "
          f"{t_ref * 1e3:9.1f} ms  (median of {n_ref})")
    print(f"    engine:                                                                      "
          f"{t_ours * 1e3:9.2f} ms  (median of {n_ours})")
    print(f"    speed-up {t_ref / t_ours:7.0f}x   (target >= 100x)")


# ------------------------------------------------- (2) against the integrator
def bench_against_integrator(n_epochs, P=60, B=10, T=200):
    plant = systems.vanderpol()
    sim = fast_simulator(plant)
    rng = np.random.default_rng(0)
    x0 = plant.sample_initial_states(P * B, rng)
    U = rng.uniform(-5, 5, (P * B, T - 1, 1))
    sim.open_loop(x0, U)
    times = []
    for _ in range(max(n_epochs, 5)):
        t = time.perf_counter()
        sim.open_loop(x0, U)
        times.append(time.perf_counter() - t)
    run_steps = P * B * (T - 1)
    t_int = float(np.median(times)) / run_steps
    targets = [_pair(TARGETS[i % 6]) for i in range(P)]
    t_epoch = _epoch_times(plant, _koopman(P), targets, list(range(P)), n_epochs)
    t_eng = t_epoch / run_steps
    print(f"(2) {P} Koopman policies trained at once, Van der Pol ({plant.rk4_substeps} RK4 substeps), "
          f"{B} runs x {T} steps each")
    print(f"    bare compiled integrator step: {t_int * 1e6:7.3f} us per run-step")
    print(f"    engine epoch:                  {t_eng * 1e6:7.3f} us per run-step "
          f"({t_epoch * 1e3:.1f} ms per epoch, {t_epoch / P * 1e3:.2f} ms per policy-epoch)")
    print(f"    ratio {t_eng / t_int:5.2f}x   (target <= 5x)")


# ------------------------------------------------------------- (3) projection
def _per_policy_epoch_cost(name, n_epochs, P=60):
    """Per-policy cost of an epoch at the batch sizes the sweep uses, validation included."""
    plant = systems.get_system(name)
    D = plant.n_outputs
    targets = [_pair(TARGETS[i % 6]) for i in range(P)]
    psi = mlp_init((D, 8, 2), range(P))
    A = torch.tensor([[0.98, -0.2], [0.2, 0.98]], dtype=torch.float64).repeat(P, 1, 1)
    Bm = torch.tensor([[0.0], [0.1]], dtype=torch.float64).repeat(P, 1, 1)
    t_k = _epoch_times(plant, KoopmanPolicy(psi, A, Bm, targets), targets, list(range(P)), n_epochs)
    t_r = _epoch_times(plant, MLPPolicy(mlp_init((D, 8, 2, 1), range(P))), targets, list(range(P)),
                       n_epochs)
    # Validation: n_validation deterministic runs every eval_every epochs.
    cfg = TrainConfig()
    val = 1 + cfg.n_validation / (cfg.eval_every * cfg.batch_size)
    return t_k / P * val, t_r / P * val


def bench_projection(stop_runs, n_epochs):
    print("(3) projected wall time of Table 1 at the paper's protocol "
          "(4 systems x 6 targets x 10 seeds x {ours, RL})")
    costs = {name: _per_policy_epoch_cost(name, n_epochs) for name in systems.PAPER_SYSTEMS}
    for name, (ck, cr) in costs.items():
        print(f"    {name:16s} per policy-epoch (60 at once, validation included): "
              f"ours {ck * 1e3:5.2f} ms, RL {cr * 1e3:5.2f} ms")
    if stop_runs:
        from koopman_place import design_many
        t = time.perf_counter()
        plant = systems.vanderpol()
        jobs = [(_pair(lam), s) for s in range(stop_runs) for lam in TARGETS]
        stops = {}
        for method in ("koopman", "rl"):
            ctrls = design_many(plant, jobs, method)
            stops[method] = [c.info["stop_epoch"] for c in ctrls]
        mean_stop = {m: float(np.mean(v)) for m, v in stops.items()}
        print(f"    real runs at the paper protocol (Van der Pol, 6 targets x {stop_runs} seed(s), "
              f"{time.perf_counter() - t:.0f} s): mean stopping epoch ours {mean_stop['koopman']:.0f}, "
              f"RL {mean_stop['rl']:.0f}")
    else:
        mean_stop = {"koopman": 10_000.0, "rl": 10_000.0}
        print("    no real runs (--stop-runs 0): assuming every run goes to max_epochs = 10,000")
    seeds, n_targets = 10, 6
    total = sum(seeds * n_targets * (ck * mean_stop["koopman"] + cr * mean_stop["rl"])
                for ck, cr in costs.values())
    print(f"    policy-gradient work: {total / 3600:.2f} core-hours -> {total / 2 / 60:.0f} min "
          f"on 2 cores (target <= 60 min; SN/SL fits and evaluations add a few minutes)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=30, help="epochs timed per measurement (>= 20)")
    ap.add_argument("--reference-epochs", type=int, default=3)
    ap.add_argument("--stop-runs", type=int, default=1,
                    help="seeds of real paper-protocol runs (x 6 targets x 2 methods) for the "
                         "mean stopping epoch; 0 skips them")
    ap.add_argument("--only", choices=("1", "2", "3"), default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread, {os.cpu_count()} cores")
    if args.only in (None, "1"):
        bench_against_reference(args.reference_epochs, args.epochs)
    if args.only in (None, "2"):
        bench_against_integrator(args.epochs)
    if args.only in (None, "3"):
        bench_projection(args.stop_runs, args.epochs)


if __name__ == "__main__":
    main()
