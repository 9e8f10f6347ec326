"""RESULTS.md: the generated report of one or more results folders (Table 1, the textbook and
model-based comparisons, the one-to-one Table 2, the multi-input table), with a human discussion."""

import datetime
import os

import numpy as np

from . import analysis
from .store import read_manifest, read_records
from .tables import (_BEGIN_DISCUSSION, _END_DISCUSSION, METHOD_LABELS, METHOD_ORDER,
                     MODEL_BASED_ORDER, comparison_summary, format_markdown, summary_lines,
                     table_rows)

__all__ = ["results_markdown"]


def _fmt_seconds(s):
    if s is None:
        return "unknown"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d} (h:mm:ss, {s} s)"


def _options_vs_defaults(options):
    from ..options import DesignOptions
    default = {k: v for k, v in DesignOptions().to_json().items()
               if k not in ("progress", "callback")}
    diff = {}
    for k, v in (options or {}).items():
        d = default.get(k)
        if isinstance(d, tuple):
            d = list(d)
        if v != d:
            diff[k] = (v, d)
    return diff


def _run_lines(out, records, manifest, profile=None):
    """The "Run" facts of one results folder: profile, seeds, options, wall time, machine, commit."""
    ok = [r for r in records if r.get("status") == "ok"
          and (profile is None or r.get("profile") == profile)]
    failed = [r for r in records if r.get("status") != "ok"
              and (profile is None or r.get("profile") == profile)]
    sessions = manifest.get("sessions", [])
    settings = manifest.get("profile_settings", {})
    L = []
    prof = profile or manifest.get("profile") or sorted({r.get("profile") for r in ok} or {"?"})
    L.append(f"- **Folder**: `{os.path.relpath(out) if not os.path.isabs(out) else out}`")
    L.append(f"- **Profile**: `{prof}` — {settings.get('description', '')}")
    if settings:
        seeds = manifest.get("selection", {}).get("seeds", [])
        L.append(f"- **Experiments**: {len(seeds)} seeds ({_seed_text(seeds)}) per (system, "
                 f"target, method); {settings.get('n_eval_runs')} evaluation runs each; "
                 f"{manifest.get('eval_seed_rule', '')} (the same runs for every method and "
                 f"target: paired comparisons).")
    diff = _options_vs_defaults(manifest.get("design_options"))
    if diff:
        L.append("- **Options differing from the defaults** (DesignOptions): "
                 + ", ".join(f"`{k}={v!r}` (default {d!r})" for k, (v, d) in sorted(diff.items())))
    elif manifest.get("design_options"):
        L.append("- **Options**: the defaults (DesignOptions; the paper's protocol, with the "
                 "README's decisions).")
    if sessions:
        total = sum(s.get("wall_time") or 0.0 for s in sessions)
        L.append(f"- **Wall time**: {_fmt_seconds(total)} over {len(sessions)} session(s)")
        for s in sessions:
            load = s.get("load_average_start")
            load_txt = f", load average at start {load[0]:.2f}" if load else ""
            L.append(f"  - `{s.get('command') or '(library call)'}` — {s.get('status')}, "
                     f"{_fmt_seconds(s.get('wall_time'))}, started {s.get('started')}, "
                     f"engine {s.get('engine')} with {s.get('workers')} worker(s), "
                     f"{s.get('n_pending')} runs to do{load_txt}")
        m = sessions[-1].get("machine", {})
        L.append(f"- **Machine**: {m.get('cpu', '?')}, {m.get('cpu_count', '?')} cores, "
                 f"{m.get('platform', '?')}")
    compute = {}
    for r in ok:
        compute[r["method"]] = compute.get(r["method"], 0.0) + (r.get("wall_time") or 0.0)
    if compute:
        L.append(f"- **Compute**: {_fmt_seconds(sum(compute.values()))} summed over runs "
                 f"(design share + evaluation); per method: "
                 + ", ".join(f"{METHOD_LABELS.get(k, k)} {v:.0f} s" for k, v in compute.items()))
    versions = {}
    for r in ok:
        for k, v in (r.get("versions") or {}).items():
            versions.setdefault(k, set()).add(v)
    if versions:
        L.append("- **Versions**: " + ", ".join(f"{k} {'/'.join(sorted(map(str, v)))}"
                                                for k, v in sorted(versions.items())))
    commits = sorted({f"{r.get('git_commit')}{' (dirty)' if r.get('git_dirty') else ''}"
                      for r in ok})
    if commits:
        L.append(f"- **Git commit**: {', '.join(commits)}")
    n_planned = sessions[-1].get("n_planned") if sessions else None
    missing = "" if n_planned is None else f", {max(0, n_planned - len(ok) - len(failed))} missing"
    L.append(f"- **Runs**: {len(ok)} finished, {len(failed)} failed{missing}\n")
    return L, failed


def _comparison_lines(rows, records, profile, model_based=True):
    L = []
    b, n = analysis.bold_count(rows, "koopman")
    if n:
        L.append(f"- **Ours is bold in {b} of {n} rows** against "
                 + ", ".join(METHOD_LABELS[m] for m in rows[0].cells if m != "koopman")
                 + " (paired t-test at 5%).")
    L += analysis.versus_lines(analysis.versus(rows, "koopman", "linearize"))
    if model_based:
        mb = table_rows(records, profile=profile, paper=False, methods=MODEL_BASED_ORDER)
        if mb and mb[0].cells["pathwise"].n:
            L += analysis.versus_lines(analysis.versus(mb, "pathwise", "linearize"))
            L += analysis.versus_lines(analysis.versus(mb, "pathwise", "koopman"))
            b, n = analysis.bold_count(mb, "pathwise")
            L.append(f"- Ours-PW is bold in {b} of {n} rows of the model-based table.")
    L += analysis.seed_robustness_lines(analysis.seed_robustness(records, "koopman", profile))
    return L


def _failed_lines(failed):
    if not failed:
        return []
    L = ["## Failed runs\n", "| system | method | \\|λ\\| | arg λ | seed | stage | error |",
         "|---|---|---:|---:|---:|---|---|"]
    for r in failed[:50]:
        t = r["target"]
        err = str(r.get("error", "")).replace("|", "\\|")[:200]
        L.append(f"| {r['system']} | {r['method']} | {t['abs']:.2f} | {t['arg']:.1f} | "
                 f"{r['seed']} | {r.get('stage')} | {err} |")
    if len(failed) > 50:
        L.append(f"\n… and {len(failed) - 50} more (see the result files).")
    L.append("")
    return L


def results_markdown(out, *, discussion=None, command=None, profile=None, alpha=0.05,
                     one_to_one=None, multi=None, previous=None):
    """The full RESULTS.md document for a results folder, as a string.

    Everything in it is generated from the stored results and the sweep
    manifests, apart from the discussion section, which is read verbatim from
    the file `discussion` (default ``OUT/discussion.md``, if it exists).

    Parameters
    ----------
    out : str
        Results folder of :func:`koopman_place.experiments.run_sweep` (the
        paper's protocol).
    discussion : str, optional
        Path of the human-written discussion (Markdown).
    command : str, optional
        The command that generates this document (printed in its header).
    profile : str, optional
        Use only the records of this profile.
    one_to_one : str, optional
        Results folder of the sweep trained and evaluated with the one-to-one
        metric (profile ``paper-one-to-one``): Table 2.
    multi : str, optional
        Results folder of the multi-input sweep (profile ``multi``).
    previous : str, optional
        Results folder of an earlier sweep of the same protocol: a section
        lists the Table 1 cells that moved beyond 2 combined standard errors.
    """
    records = read_records(out)
    manifest = read_manifest(out)
    rows = table_rows(records, alpha=alpha, profile=profile)
    summary = comparison_summary(rows)
    L = []
    L.append("# Results: Table 1 of Iwata & Kawahara, with the textbook design and model-based "
             "learners beside it\n")
    L.append("> **Generated file: do not edit by hand.** Every number below comes from the result "
             "files in the results folders; regenerate with\n"
             f"> `{command or 'koopman-place table ' + out + ' --results-md RESULTS.md'}`.\n"
             "> Only the discussion section is human-written, and it lives in its own file.\n")
    L.append("Methods: **Ours** (the proposed method: SN and data-driven linear starts selected "
             "by validation, then REINFORCE through the Ackermann layer), **SL**, **SN**, "
             "**RL** (the paper's baselines), **LIN** (the textbook design: linearise at the "
             "operating point, discretise, place; it reads the equations), **Ours-PW** and "
             "**RL-PW** (the same policies trained by exact gradients through the plant model; "
             "they read the equations too).\n")

    L.append("## Run\n")
    run, failed = _run_lines(out, records, manifest, profile)
    L += run

    L.append("## Summary (generated)\n")
    L.extend(summary_lines(summary))
    L += _comparison_lines(rows, records, profile)
    L.append("")

    L.append("## Table 1 (the paper's metric)\n")
    L.append(format_markdown(rows, paper=True, heading_level=3))

    mb = table_rows(records, alpha=alpha, profile=profile, paper=False, methods=MODEL_BASED_ORDER)
    if mb and any(r.cells["pathwise"].n or r.cells["rl-pathwise"].n for r in mb):
        L.append("## Table 1, model-based learners (the paper's metric)\n")
        L.append("The pathwise learners beside the textbook design and ours (REINFORCE); bold "
                 "among these four columns.\n")
        L.append(format_markdown(mb, paper=False, heading_level=3, legend=True))

    alt = table_rows(records, alpha=alpha, profile=profile, paper=False, metric="mae_one_to_one",
                     methods=METHOD_ORDER + ("pathwise", "rl-pathwise"))
    if alt and any(np.isfinite(c.mean) for r in alt for c in r.cells.values() if c.n):
        L.append("## Table 1 evaluated with the one-to-one metric (trained with the paper's)\n")
        L.append("The same controllers as Table 1, scored by the optimal one-to-one assignment "
                 "of targets to DMD eigenvalues instead of the nearest estimate; bold among "
                 "all columns.\n")
        L.append(format_markdown(alt, paper=False, heading_level=3, legend=False))

    deg = analysis.degenerate_summary(records, METHOD_ORDER + ("pathwise", "rl-pathwise"), profile)
    if deg:
        L.append("## Degenerate evaluation runs\n")
        L.append("Share of evaluation runs that are *constant* (every channel's std over the last "
                 "half below 3 noise std) / *saturated* (a state or control at its bound on more "
                 "than half of the last half), over all targets and seeds "
                 "(:func:`koopman_place.diagnostics.degenerate_runs`). A constant run's DMD "
                 "eigenvalues are {1, 0}, which the paper's nearest-match error scores 0 against "
                 "{1, 1}; for decaying targets, runs settle, so the last half is noise by "
                 "design.\n".replace(":func:`koopman_place.diagnostics.degenerate_runs`",
                                      "`koopman_place.diagnostics.degenerate_runs`"))
        L += analysis.degenerate_lines(deg, METHOD_ORDER + ("pathwise", "rl-pathwise"))
        L.append("")

    if one_to_one is not None:
        recs2 = read_records(one_to_one)
        run2, failed2 = _run_lines(one_to_one, recs2, read_manifest(one_to_one))
        # Methods that do not train on the metric (SL, SN, LIN) are the same
        # controllers under either metric: where the one-to-one sweep did not
        # run them, their one-to-one scores on the same evaluation runs come
        # from the main sweep.
        have = {r["method"] for r in recs2 if r.get("status") == "ok"}
        recs2 = recs2 + [dict(r, mae=r["mae_one_to_one"]) for r in records
                         if r.get("status") == "ok" and r["method"] in ("sl", "sn", "linearize")
                         and r["method"] not in have and r.get("mae_one_to_one") is not None
                         and (profile is None or r.get("profile") == profile)]
        rows2 = table_rows(recs2, alpha=alpha, paper=False)
        L.append("## Table 2: trained and evaluated with the one-to-one metric\n")
        L.append("Ours, RL and the pathwise learners trained, validated and evaluated with the "
                 "one-to-one error (their own sweep, below); SL, SN and LIN do not train on the "
                 "metric, so where that sweep did not run them their columns are the one-to-one "
                 "scores of the Table 1 controllers on the same evaluation runs.\n")
        failed += failed2
        L += run2
        L += _comparison_lines(rows2, recs2, None)
        L.append("")
        L.append(format_markdown(rows2, paper=False, heading_level=3))
        mb2 = table_rows(recs2, alpha=alpha, paper=False, methods=MODEL_BASED_ORDER)
        if mb2 and any(r.cells["pathwise"].n for r in mb2):
            L.append("### Table 2, model-based learners\n")
            L.append(format_markdown(mb2, paper=False, heading_level=4, legend=False))

    if multi is not None:
        recs3 = read_records(multi)
        rows3 = table_rows(recs3, alpha=alpha, paper=False, methods=METHOD_ORDER)
        L.append("## Multi-input: two coupled oscillators, one actuator each\n")
        run3, failed3 = _run_lines(multi, recs3, read_manifest(multi))
        failed += failed3
        L += run3
        for other in ("sl", "sn", "linearize"):
            L += analysis.versus_lines(analysis.versus(rows3, "koopman", other))
        L.append("")
        L.append(format_markdown(rows3, paper=False, heading_level=3))
        mb3 = table_rows(recs3, alpha=alpha, paper=False, methods=MODEL_BASED_ORDER)
        if mb3 and any(r.cells["pathwise"].n for r in mb3):
            L.append("### Multi-input, model-based learners\n")
            L.append(format_markdown(mb3, paper=False, heading_level=4, legend=False))

    if previous is not None:
        old_records = read_records(previous)
        old_rows = table_rows(old_records, alpha=alpha, paper=False,
                              methods=METHOD_ORDER + ("pathwise", "rl-pathwise"))
        new_rows = table_rows(records, alpha=alpha, profile=profile, paper=False,
                              methods=METHOD_ORDER + ("pathwise", "rl-pathwise"))
        commits = sorted({str(r.get("git_commit"))[:7] for r in old_records
                          if r.get("status") == "ok" and r.get("git_commit")})
        label = f"`{previous}`" + (f" (commit {', '.join(commits)})" if commits else "")
        L.append("## Table 1 against the previous sweep\n")
        L.append(f"The same protocol, run earlier ({label}); a cell moves beyond noise when its "
                 f"mean changes by more than 2 combined standard errors.\n")
        L += analysis.compare_lines(analysis.compare_sweeps(
            old_rows, new_rows, METHOD_ORDER + ("pathwise", "rl-pathwise")), label)
        L.append("")

    L += _failed_lines(failed)

    path = discussion if discussion is not None else os.path.join(out, "discussion.md")
    L.append("## Discussion\n")
    L.append(_BEGIN_DISCUSSION.format(path=path))
    if os.path.exists(path):
        with open(path) as fh:
            L.append(fh.read().rstrip() + "\n")
    else:
        L.append(f"_No discussion yet. Write it in `{path}` and regenerate this file; the "
                 f"generator copies that file here verbatim._\n")
    L.append(_END_DISCUSSION)
    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    L.append(f"\n<sub>Generated {stamp} by koopman_place.experiments.tables.results_markdown."
             f"</sub>\n")
    return "\n".join(L)


def _seed_text(seeds):
    if not seeds:
        return "none"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


