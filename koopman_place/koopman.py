"""The proposed method: ``u = -F(A, B) psi(y)``, SN-pretrained, then end-to-end REINFORCE.

Iwata & Kawahara's learner. The Koopman autoencoder (SN) fit gives the
encoder ``psi`` and the latent model ``(A, B)``; the policy-gradient engine
then trains ``psi``, ``A`` and ``B`` together through the Ackermann layer so
that the eigenvalues Hankel DMD measures on the closed loop of the real
plant approach the targets. With several inputs the layer is the Sylvester
placement :func:`koopman_place.place`, and its free parameter ``G`` (started
at a well-conditioned closed loop) is trained too.
"""

import dataclasses
import time
import warnings

import numpy as np
import torch

from .controller import PolePlacementController, model_from_policy
from .engine import evaluate_policies, run_rngs, train_policy_gradient
from .identification import identification_data, identify_sn
from .initialisation import _stack, linear_candidates, off_bound_transitions, select_initialisation
from .policies import KoopmanPolicy
from .registry import MethodSpec, register_method

__all__ = ["design_koopman", "design_pathwise", "sn_fits_for", "koopman_policy_from_fits",
           "initial_policy", "model_based_candidate", "check_errors", "METHOD", "PATHWISE"]


def sn_fits_for(plant, jobs, options, cache, restarts=1):
    """The SN fit of every job's seed, fitted once per seed and kept in the cache.

    With ``restarts == 1`` (the paper's single fit) the fits live in
    ``cache["sn_fits"]``. With more, each seed's data is also fitted from
    ``restarts - 1`` further initialisations with the same held-out
    sequences, and the fit of least held-out loss is kept in
    ``cache[sn_cache_key(restarts)]`` (decision D21); the first fit is the
    single fit, shared with ``cache["sn_fits"]``.
    """
    K = len(jobs[0][0])
    single = cache.setdefault("sn_fits", {})
    key = sn_cache_key(restarts)
    sn_fits = cache.setdefault(key, {})
    missing = sorted({s for _, s in jobs if s not in sn_fits})
    if missing and restarts == 1:
        fit = identify_sn(plant, missing, K, options)
        for j, s in enumerate(missing):
            sn_fits[s] = fit.select([j])
    elif missing:
        # The single fit, when already made (by the SN baseline, or given), is restart 0.
        have = [s for s in missing if s in single]
        for group, ks in ((have, range(1, restarts)), ([s for s in missing if s not in single],
                                                        range(restarts))):
            if not group:
                continue
            ks = list(ks)
            fit = identify_sn(plant, group, K, options, restarts=ks)
            for j, s in enumerate(group):
                fits = [fit.select([j * len(ks) + i]) for i in range(len(ks))]
                if ks[0] == 0:
                    single[s] = fits[0]
                else:
                    fits.insert(0, single[s])
                losses = [float(f.validation_loss[0]) for f in fits]
                best = fits[int(np.argmin(losses))]
                sn_fits[s] = dataclasses.replace(best, history={
                    **best.history, "restart_validation_loss": np.array(losses)})
    for _, s in jobs:
        if sn_fits[s].A.shape[-1] != K:
            raise ValueError(f"the SN fit given for seed {s} has K = {sn_fits[s].A.shape[-1]}, "
                             f"but {K} poles were asked for")
    return sn_fits


def sn_cache_key(restarts):
    """Where :func:`sn_fits_for` keeps the fits of `restarts` restarts in a design cache."""
    return "sn_fits" if restarts == 1 else f"sn_fits_best_of_{restarts}"


def koopman_policy_from_fits(jobs, sn_fits, options):
    """A :class:`KoopmanPolicy` with one member per ``(poles, seed)`` job, from the SN fit of its seed."""
    fits = [sn_fits[seed] for _, seed in jobs]
    psi = [(torch.cat([f.psi_layers[i][0] for f in fits]), torch.cat([f.psi_layers[i][1] for f in fits]))
           for i in range(len(fits[0].psi_layers))]
    return KoopmanPolicy(psi, torch.cat([f.A for f in fits]), torch.cat([f.B for f in fits]),
                         np.stack([target for target, _ in jobs]), max_cond=options.max_cond)


def decoder_of(fit):
    """The SN decoder of a single fit as numpy layers ``[(W, b), ...]``."""
    return [(W[0].numpy().copy(), b[0].numpy().copy()) for W, b in fit.decoder_layers]


def identification_data_for(plant, seeds, options, cache):
    """Identification data of each seed, made once and kept in ``cache["data"]``."""
    data = cache.setdefault("data", {})
    missing = [s for s in seeds if s not in data]
    if missing:
        Y, U = identification_data(plant, missing, options.n_sequences, options.T,
                                   integrator=options.data_integrator)
        for i, s in enumerate(missing):
            data[s] = (Y[i], U[i])
    return data


def _sn_candidate(policy, j):
    psi = [(W[j:j + 1].detach().clone(), b[j:j + 1].detach().clone()) for W, b in policy.psi_layers()]
    return psi, policy.params["A"][j:j + 1].detach().clone(), policy.params["B"][j:j + 1].detach().clone()


def initial_policy(plant, jobs, options, cache, extra=None):
    """The starting policy of every job and a per-job report of the candidates (decision D12).

    ``options.init == "sn"`` is the paper's start (the SN fit); the other
    choices also build data-driven linear starts
    (:func:`koopman_place.initialisation.linear_candidates`) and keep, per
    job, the one with the lowest error on the engine's validation runs.
    `extra` (per job, ``None`` or a further ``(psi_layers, A, B)`` start,
    named ``"linearize"``) joins the candidates; it is ignored with
    ``init == "sn"``.
    """
    sn_fits = (sn_fits_for(plant, jobs, options, cache, restarts=options.sn_restarts)
               if options.init in ("select", "sn") else {})
    if options.init == "sn":
        policy = koopman_policy_from_fits(jobs, sn_fits, options)
        return policy, [{"chosen": "sn", "ranking": ["sn"], "validation": {}} for _ in jobs], []
    data = identification_data_for(plant, sorted({s for _, s in jobs}), options, cache)
    sn_policy = koopman_policy_from_fits(jobs, sn_fits, options) if sn_fits else None
    # State bounds locate clipped samples only where the measurement is the state.
    keep = {s: (off_bound_transitions(data[s][0], plant.state_bounds, plant.noise_std)
                if plant.output is plant.states else None) for s in {s for _, s in jobs}}
    candidates = []
    for j, (target, seed) in enumerate(jobs):
        Y, U = data[seed]
        cands = linear_candidates(Y, U, target, seed, options, keep=keep[seed])
        if options.init == "sl":
            cands = {k: v for k, v in cands.items() if k.split("[")[0] == "sl" and " x" not in k}
        elif options.init == "local":
            cands = {k: v for k, v in cands.items() if k.startswith("local")}
        if sn_policy is not None:
            cands["sn"] = _sn_candidate(sn_policy, j)
        if extra is not None and extra[j] is not None:
            cands["linearize"] = extra[j]
        if not cands:
            raise ValueError(f"no initialisation of kind {options.init!r} could place the poles "
                             f"{target} for seed {seed}")
        candidates.append(cands)
    policy, report = select_initialisation(plant, jobs, candidates, options)
    return policy, report, candidates


def _train(plant, policy, jobs, options):
    seeds = [s for _, s in jobs]
    # The backtrack (D29) is the proposed method's; the RL baseline trains as the paper.
    config = dataclasses.replace(options.train_config(), backtrack=options.backtrack)
    return train_policy_gradient(plant, policy, policy.poles, seeds, config,
                                 callback=options.callback)


def start_family(name):
    """The model a start comes from: ``"sl x1.25"`` and ``"sl"`` are both ``"sl"`` (decision D16)."""
    return name.split(" x")[0]


def _with_further_starts(policy, jobs, report, candidates, n_starts, options):
    """`policy` followed by, per job, the best-ranked starts of up to ``n_starts - 1`` further families.

    Returns the batch and the list of ``(job, name)`` of the appended
    starts; every appended start trains on its job's seed (the same runs), so
    best validation errors compare. Several-input policies (with a learnt
    ``G``) and a design without candidates get no further starts.
    """
    extra = []
    if n_starts > 1 and candidates and "G" not in policy.params:
        for j, r in enumerate(report):
            families = {start_family(r["chosen"])}
            for name in r["ranking"]:
                if len(families) >= n_starts:
                    break
                if start_family(name) not in families:
                    families.add(start_family(name))
                    extra.append((j, name))
    if not extra:
        return policy, extra
    psi, A, B = _stack([candidates[j][name] for j, name in extra])
    more = KoopmanPolicy(psi, A, B, np.stack([jobs[j][0] for j, _ in extra]), max_cond=options.max_cond)
    return _concat(policy, more), extra


def _start_indices(jobs, extra):
    """Per job, the batch indices of its starts: the job's own first, then its appended ones."""
    own = [[j] for j in range(len(jobs))]
    for i, (j, _) in enumerate(extra):
        own[j].append(len(jobs) + i)
    return own


def _keep_best_start(all_results, own):
    """Per job, the batch index of its start (`own`: :func:`_start_indices`) of lowest best
    validation error, the first on ties."""
    return [min(ks, key=lambda k: all_results[k].best_validation_error) for ks in own]


def _probe_other_family(plant, jobs, options, report, candidates, results, restarts,
                        epochs_trained, final, member):
    """Train the best start of another model family briefly; keep it when it beats the result.

    A start's validation error predicts its trained error poorly across
    families (an SN fit and a linear model that start level can end a factor
    of several apart), and which family is best varies with the seed's data.
    So, per job, the best-ranked start whose family (:func:`start_family`)
    differs from those already trained is trained for
    ``options.probe_epochs`` epochs; if its best validation error is below
    the job's result, it is trained on from there (at most
    ``min(max_epochs, patience)`` more epochs) and replaces the result
    (decision D16 of the README). Updates `results`, `report`,
    `epochs_trained` and the parameters of `final` in place; returns, per
    job, None or a dict (``start``, ``best_validation_error``, ``won``).
    """
    out = [None] * len(jobs)
    if options.probe_epochs <= 0 or not candidates:
        return out
    probe = []
    for j, r in enumerate(report):
        tried = {start_family(n) for n in r.get("tried", r["ranking"][:restarts[j] + 1])}
        alt = next((n for n in r["ranking"] if start_family(n) not in tried), None)
        if alt is not None and results[j].stop_reason != "interrupted":
            probe.append((j, alt))
    if not probe:
        return out
    psi, A, B = _stack([candidates[j][alt] for j, alt in probe])
    trial = KoopmanPolicy(psi, A, B, np.stack([jobs[j][0] for j, _ in probe]),
                          max_cond=options.max_cond)
    short = dataclasses.replace(options, max_epochs=min(options.max_epochs, options.probe_epochs))
    trial_results = _train(plant, trial, [jobs[j] for j, _ in probe], short)
    wins = [i for i, (j, _) in enumerate(probe) if trial_results[i].best_epoch > 0
            and trial_results[i].best_validation_error < results[j].best_validation_error]
    for i, (j, _) in enumerate(probe):
        epochs_trained[j] += trial_results[i].stop_epoch
    if wins:
        # The winners go on from their best probe parameters (trial holds them);
        # the continuation validates them first, so it can only improve on them.
        more = dataclasses.replace(options, max_epochs=min(options.max_epochs, options.patience))
        cont = trial.select(wins)
        cont_results = _train(plant, cont, [jobs[probe[i][0]] for i in wins], more)
        for w, i in enumerate(wins):
            j, c = probe[i][0], cont_results[w]
            epochs_trained[j] += c.stop_epoch
            # The result is the continuation's (its history, epochs and best epoch);
            # a win is progress by itself: it beat a result no worse than its own start.
            results[j] = c
            report[j]["chosen"] = probe[i][1]
            with torch.no_grad():
                for k in final.params:
                    final.params[k][member[j]] = cont.params[k][w]
    for i, (j, alt) in enumerate(probe):
        out[j] = {"start": alt, "best_validation_error": float(trial_results[i].best_validation_error),
                  "won": i in wins}
    return out


def check_errors(plant, batch, member, jobs, options):
    """Per job, the mean error of its kept policy ``batch[member[j]]`` on fresh check runs, or None.

    The ``options.check_runs`` runs come from their own random stream of the
    job's seed (``"check"`` of :func:`koopman_place.engine.run_rngs`), apart
    from the training, validation and evaluation runs, so the error does
    not share the luck of the validation runs that chose the parameters
    (decision D24 of the README).
    """
    if options.check_runs == 0:
        return [None] * len(jobs)
    rngs = run_rngs([seed for _, seed in jobs], "check")
    return [float(evaluate_policies(plant, batch.select(m), target, options.check_runs, rng,
                                    options.T, options.delay, options.matching).mean())
            for m, (target, _), rng in zip(member, jobs, rngs)]


def _training_flags(res, check_error, won, options):
    """The ``(flag, message)`` pairs a trained job earns (decision D24 of the README).

    ``"no_progress"``: training never improved on its start (and no probe
    won). ``"little_progress"``: the best validation error is less than
    ``options.warn_ratio`` times below the start's, or every improvement came
    in the first five validations before training stopped for patience.
    ``"check_mismatch"``: the error on the fresh check runs
    (:func:`check_errors`) exceeds the best validation error by more than
    ``options.warn_ratio``. ``"not_converged"``: training reached
    ``options.max_epochs`` with its best validation error less than
    ``options.patience`` epochs old, so it was still improving (decision D28;
    a restart, whose budget is at most `patience` epochs, is not flagged so).
    """
    flags = []
    if res.stop_reason == "interrupted":
        return flags
    best, ratio = res.best_validation_error, options.warn_ratio
    if res.best_epoch == 0 and not won:
        flags.append(("no_progress", f"end-to-end training never improved on its start "
                                     f"(validation error {best:.4g}); the controller is that start"))
    elif res.best_epoch > 0:
        start = res.history["validation_error"][0]
        # Stopped by patience with every improvement in the first five validations: stalled.
        early = res.stop_reason == "patience" and res.best_epoch <= 5 * options.eval_every
        if best * ratio > start or early:
            flags.append(("little_progress", f"end-to-end training took the validation error "
                                             f"only from {start:.4g} to {best:.4g}"
                                             + (f", all by epoch {res.best_epoch}" if early else "")))
    # Only the design's own cap: a restart's shorter budget (at most `patience`) is by design.
    if (res.stop_reason == "max_epochs" and res.best_epoch > 0
            and res.stop_epoch >= options.max_epochs
            and res.stop_epoch - res.best_epoch < options.patience):
        flags.append(("not_converged", f"training reached max_epochs ({res.stop_epoch}) still "
                                       f"improving (best validation error {best:.4g} at epoch "
                                       f"{res.best_epoch}); more epochs may lower the error"))
    if check_error is not None and check_error > ratio * best:
        flags.append(("check_mismatch", f"its error on fresh check runs, {check_error:.4g}, "
                                        f"is more than {ratio:g}x its validation error {best:.4g}"))
    return flags


def design_koopman(plant, jobs, options, *, cache):
    """Controllers of the proposed method for each ``(poles, seed)`` job, trained as one batch.

    The start is chosen by validation among the SN fit and data-driven
    linear models (``options.init``, decision D12 of the README); training is
    the paper's REINFORCE through the Ackermann layer, keeping the best
    validation parameters. A job whose training never improves on its start
    is trained again from the best start of a model not tried yet
    (``options.restarts``; a scaled gain of D15 counts as its model), and
    a warning says when the result is still no better than its start. The
    best start of another model family is then trained briefly and replaces
    the result when it beats it (``options.probe_epochs``, decision D16;
    ``info["probe"]``).

    Parameters
    ----------
    plant : systems.ControlSystem
    jobs : list of (poles, seed)
    options : koopman_place.DesignOptions
    cache : dict
        Shared by the calls of one sweep: ``cache["sn_fits"]`` holds the SN
        fits by seed and ``cache["data"]`` the identification data.

    Returns
    -------
    list of PolePlacementController
    """
    t0 = time.perf_counter()
    policy, report, candidates = initial_policy(plant, jobs, options, cache)
    t_init = time.perf_counter() - t0
    # The chosen start and the best starts of further model families, side by side (D23).
    final, extra = _with_further_starts(policy, jobs, report, candidates, options.starts, options)
    all_results = _train(plant, final, jobs + [jobs[j] for j, _ in extra], options)
    own = _start_indices(jobs, extra)
    member = _keep_best_start(all_results, own)
    results = [all_results[m] for m in member]
    starts = [_starts_of(ks, report[j]["chosen"], all_results, jobs, extra) for j, ks in enumerate(own)]
    for j, m in enumerate(member):
        if m != j:
            report[j]["chosen"] = extra[m - len(jobs)][1]
    restarts = [0] * len(jobs)
    stops = [[all_results[k].stop_epoch for k in ks] for ks in own]
    epochs_trained = [sum(st) for st in stops]
    # Epochs of the training loop a job took part in (its starts share them).
    engine_epochs = [max(st) for st in stops]
    # A restart goes to the best-ranked start of a model not tried yet: the next in the
    # ranking is mostly the same model at another gain (D15), which stalls alike.
    tried = [list(starts[j]) if candidates and report[j]["ranking"] else []
             for j in range(len(jobs))]

    def next_start(j):
        families = {start_family(n) for n in tried[j]}
        return next((n for n in report[j]["ranking"] if start_family(n) not in families), None)

    for _ in range(options.restarts):
        if not candidates:
            break
        stuck = [j for j, r in enumerate(results) if r.best_epoch == 0
                 and next_start(j) is not None]
        if not stuck:
            break
        names = [next_start(j) for j in stuck]
        for j, name in zip(stuck, names):
            tried[j].append(name)
        nxt = [candidates[j][name] for j, name in zip(stuck, names)]
        psi, A, B = _stack(nxt)
        retry = KoopmanPolicy(psi, A, B, np.stack([jobs[j][0] for j in stuck]),
                              max_cond=options.max_cond)
        # A restart is bounded by the patience: it must beat the first run soon to matter.
        retry_opts = dataclasses.replace(options, max_epochs=min(options.max_epochs,
                                                                 options.patience))
        retry_results = _train(plant, retry, [jobs[j] for j in stuck], retry_opts)
        merged = final.select(list(range(final.n_policies)))
        for i, j in enumerate(stuck):
            restarts[j] += 1
            epochs_trained[j] += retry_results[i].stop_epoch
            engine_epochs[j] += retry_results[i].stop_epoch
            # A retry that never moved off its start is only a different start:
            # the ranking (D17) already preferred the first one.
            if (retry_results[i].best_epoch > 0
                    and retry_results[i].best_validation_error < results[j].best_validation_error):
                results[j] = retry_results[i]
                report[j]["chosen"] = names[i]
                with torch.no_grad():
                    for k in merged.params:
                        merged.params[k][member[j]] = retry.params[k][i]
        final = merged
    for j in range(len(jobs)):
        report[j]["tried"] = tried[j]
    probes = _probe_other_family(plant, jobs, options, report, candidates, results, restarts,
                                 epochs_trained, final, member)
    checks = check_errors(plant, final, member, jobs, options)
    wall = time.perf_counter() - t0
    sn_fits = cache.get(sn_cache_key(options.sn_restarts), {})
    out = []
    for j, ((target, seed), res) in enumerate(zip(jobs, results)):
        fit = sn_fits.get(seed)
        info = {"seed": seed, "wall_time": wall / len(jobs), "batch_wall_time": wall,
                "init_wall_time": t_init, "stop_epoch": res.stop_epoch,
                "stop_reason": res.stop_reason, "best_epoch": res.best_epoch,
                "n_skipped": res.n_skipped, "best_validation_error": res.best_validation_error,
                "init": report[j]["chosen"], "init_validation": report[j]["validation"],
                "init_selection": report[j].get("selection", {}),
                "restarts": restarts[j], "epochs_trained": epochs_trained[j],
                "engine_epochs": engine_epochs[j],
                "backtrack_epochs": [int(e) for e in res.history.get("backtrack_epoch", ())],
                "tried_starts": list(report[j].get("tried", []))}
        if len(starts[j]) > 1:
            info["starts"] = starts[j]
        if probes[j] is not None:
            info["probe"] = probes[j]
        if fit is not None:
            info["sn_best_epoch"] = int(fit.best_epoch[0])
            if "restart_validation_loss" in fit.history:
                info["sn_restart_validation_loss"] = fit.history["restart_validation_loss"].tolist()
        won = probes[j] is not None and probes[j]["won"]
        if checks[j] is not None:
            info["check_error"] = checks[j]
        flags = _training_flags(res, checks[j], won, options)
        if flags:
            info["flag"], info["flags"] = flags[0][0], [f for f, _ in flags]
            what = "; ".join(msg for _, msg in flags)
            warnings.warn(f"design for poles {np.round(target, 4)} (seed {seed}), start "
                          f"{report[j]['chosen']!r}, {restarts[j]} restart(s): {what}",
                          UserWarning, stacklevel=3)
        out.append(PolePlacementController(
            plant, "koopman", target, final.select(member[j]),
            model=model_from_policy(final, member[j]),
            decoder=decoder_of(fit) if fit is not None and report[j]["chosen"] == "sn" else None,
            history=res.history, info=info, options=options))
    return out


METHOD = register_method(MethodSpec(
    "koopman", design_koopman, trains=True,
    summary="the paper's method: u = -F(A, B) psi(y) (Ackermann, or place with a learnt G "
            "for several inputs), SN-pretrained, then end-to-end REINFORCE through it"))


# ----------------------------------------------------------- pathwise


def model_based_candidate(plant, poles, seed, options):
    """The textbook linearisation design as a Koopman-policy start (reads the plant's equations).

    The operating point follows decision D9 of the README
    (:meth:`systems.ControlSystem.operating_point`); the discretised
    linearisation gives ``k`` by pole placement (extra poles as D6), written
    as ``u = u_e - k (y - x_e)`` through
    :func:`~koopman_place.initialisation.affine_koopman_parameters`. Only
    for plants measured through the identity (``y = x``); None otherwise or
    when the design fails.
    """
    from ._validation import complete_pole_set
    from .initialisation import _latent_pair, _place, affine_koopman_parameters
    if plant.output is not plant.states:
        return None
    try:
        op = plant.operating_point(options.operating_point or "auto") if isinstance(
            options.operating_point, (str, type(None))) else None
        x_e, u_e = (op.x, op.u) if op is not None else (
            np.asarray(options.operating_point[0], float), np.asarray(options.operating_point[1], float))
        A, B = plant.linearize(x_e, u_e)
        design = complete_pole_set(poles, plant.n_states, options.extra_poles, label="the linear start")
        k = _place(A, B, design, options.max_cond)
        A_lat, B_lat = _latent_pair(A, B, len(poles))
        return affine_koopman_parameters(k, x_e, u_e, A_lat, B_lat, poles, options.hidden, seed,
                                         options.max_cond)
    except (ValueError, np.linalg.LinAlgError):
        return None


def _pathwise_config(options):
    from .pathwise_train import PathwiseConfig
    return PathwiseConfig(max_steps=options.pathwise_steps, batch_size=options.batch_size,
                          lr=options.pathwise_lr, T=options.T, delay=options.delay,
                          eval_every=options.pathwise_eval_every,
                          patience=options.pathwise_patience, n_validation=options.n_validation,
                          matching=options.matching, backtrack=options.pathwise_backtrack,
                          lr_decay=options.pathwise_lr_decay,
                          plateau_decays=options.pathwise_plateau_decays,
                          lr_schedule=options.pathwise_lr_schedule,
                          clamp_gradient=options.pathwise_clamp_gradient,
                          dmd=options.dmd_kernel)


def _result_info(res, seed, wall, n_jobs):
    return {"seed": seed, "wall_time": wall / n_jobs, "batch_wall_time": wall,
            "stop_epoch": res.stop_epoch, "stop_reason": res.stop_reason,
            "best_epoch": res.best_epoch, "n_skipped": res.n_skipped,
            "best_validation_error": res.best_validation_error}


def design_pathwise(plant, jobs, options, *, cache):
    """The proposed policy trained by exact gradients through the plant model (model-based).

    The policy is that of the proposed method, ``u = -F(A, B) psi(y)``.
    Its start is chosen on the validation runs among the SN fit, the
    data-driven linear starts and the textbook linearisation design (which
    reads the equations); training differentiates the Hankel DMD eigenvalue
    error of deterministic noisy closed-loop runs through the compiled RK4
    simulator and its CasADi adjoint
    (:func:`koopman_place.pathwise_train.train_pathwise`), keeping the best
    validation parameters. Needs the plant's equations, as the
    linearisation design does. With ``options.pathwise_starts > 1`` the
    best-ranked starts of further model families (:func:`start_family`) are
    trained beside the chosen one on the same runs and the lowest best
    validation error is kept (decision D22 of the README;
    ``info["pathwise_starts"]`` holds each start's error).
    """
    from .pathwise_train import train_pathwise
    t0 = time.perf_counter()
    extra = None if options.init == "sn" else [
        model_based_candidate(plant, target, seed, options) for target, seed in jobs]
    policy, report, candidates = initial_policy(plant, jobs, options, cache, extra=extra)
    t_init = time.perf_counter() - t0
    # Per job, the chosen start and the best-ranked starts of further model families (D22):
    # all trained side by side, the lowest best validation error kept.
    batch, extra_starts = _with_further_starts(policy, jobs, report, candidates,
                                               options.pathwise_starts, options)
    seeds = [s for _, s in jobs] + [jobs[j][1] for j, _ in extra_starts]
    all_results = train_pathwise(plant, batch, batch.poles, seeds, _pathwise_config(options),
                                 callback=options.callback)
    # member[j]: the index in `batch` of job j's kept policy.
    own = _start_indices(jobs, extra_starts)
    member = _keep_best_start(all_results, own)
    wall = time.perf_counter() - t0
    out = []
    for j, (target, seed) in enumerate(jobs):
        m = member[j]
        res = all_results[m]
        info = _result_info(res, seed, wall, len(jobs))
        chosen = report[j]["chosen"] if m == j else extra_starts[m - len(jobs)][1]
        info.update(init=chosen, init_validation=report[j]["validation"],
                    gradient="pathwise", init_wall_time=t_init)
        mine = _starts_of(own[j], report[j]["chosen"], all_results, jobs, extra_starts)
        if len(mine) > 1:
            info["pathwise_starts"] = mine
        out.append(PolePlacementController(
            plant, "pathwise", target, batch.select(m), model=model_from_policy(batch, m),
            history=res.history, info=info, options=options))
    return out


def _starts_of(ks, first, all_results, jobs, extra):
    """A job's trained starts (batch indices `ks`, the first named `first`), by name, with their
    best validation errors."""
    names = [first] + [extra[k - len(jobs)][1] for k in ks[1:]]
    return {name: float(all_results[k].best_validation_error) for name, k in zip(names, ks)}


def _concat(a, b):
    """One :class:`KoopmanPolicy` batch of the policies of `a` followed by those of `b`."""
    from .policies import policy_from_state
    sa, sb = a.state_dict(), b.state_dict()
    if set(sa["params"]) != set(sb["params"]):
        raise ValueError("the two policy batches must have the same parameters")
    sa["params"] = {k: np.concatenate([v, sb["params"][k]]) for k, v in sa["params"].items()}
    sa["poles"] = np.concatenate([sa["poles"], sb["poles"]])
    return policy_from_state(sa)


PATHWISE = register_method(MethodSpec(
    "pathwise", design_pathwise, trains=True, needs_model=True,
    summary="the proposed policy trained by exact gradients through the plant model "
            "(CasADi adjoint of the compiled RK4 rollout); needs the equations"))
