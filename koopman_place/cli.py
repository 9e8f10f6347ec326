"""The ``koopman-place`` command line: reproduce Table 1, build its tables, RESULTS.md and figures.

Usage::

    koopman-place reproduce [--profile paper|quick|paper-one-to-one|multi|smoke]
                            [--systems S ...] [--methods M ...] [--targets ABS:ARG ...]
                            [--seeds N] [--eval-runs N] [--out DIR]
                            [--engine local|dask] [--address tcp://HOST:8786] [--workers N]
                            [--seeds-per-unit N] [--retry-failed] [--set KEY=VALUE ...]
                            [--no-shared-dir] [--no-report] [--no-figures] [--quiet]
    koopman-place table DIR [--format markdown|latex|csv] [--out FILE] [--no-paper]
                            [--no-summary] [--results-md FILE] [--discussion FILE]
                            [--profile NAME]
    koopman-place figures DIR [--out FOLDER]
    koopman-place profiles
    koopman-place export CONTROLLER.npz (--c DIR [--name NAME] | --onnx FILE | --casadi FILE)

``python -m koopman_place`` is the same program. ``reproduce`` resumes: run the
same command again after an interruption and only the missing runs are done.
At its end it writes ``DIR/table.md``, ``DIR/RESULTS.md`` and
``DIR/figures/figure{2,3}.{png,pdf}`` unless told not to.
"""

import argparse
import json
import math
import os
import shlex
import signal
import sys

__all__ = ["main", "build_parser"]

_METHOD_ALIASES = {"ours": "koopman"}


def _target(text):
    try:
        a, g = text.split(":")
        a, g = float(a), float(g)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a target is ABS:ARG, e.g. 0.96:0.2; got {text!r}")
    if not (math.isfinite(a) and math.isfinite(g)) or a <= 0:
        raise argparse.ArgumentTypeError(f"a target ABS:ARG needs a finite ABS > 0 and a finite "
                                         f"ARG, got {text!r}")
    return a, g


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _method(text):
    from .registry import available_methods
    name = _METHOD_ALIASES.get(text.lower(), text.lower())
    if name not in available_methods():
        raise argparse.ArgumentTypeError(
            f"unknown method {text!r}; choose from ours (= koopman), "
            f"{', '.join(available_methods())}")
    return name


def _setting(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        value = json.loads(value)
    except ValueError:
        pass
    return key.strip(), value


def build_parser():
    """The argument parser of ``koopman-place``."""
    from systems import SYSTEMS

    from .experiments import PROFILES
    p = argparse.ArgumentParser(
        prog="koopman-place",
        description="Data-driven pole placement via Koopman invariant subspaces: reproduce the "
                    "experiments of Iwata & Kawahara (Table 1, Figures 2-3).")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("reproduce", help="run (or resume) the Table 1 sweep",
                       description="Run the sweep systems x targets x methods x seeds into DIR, "
                                   "skipping finished runs, then write the tables, RESULTS.md and "
                                   "figures.")
    r.add_argument("--profile", default="paper", choices=sorted(PROFILES),
                   help="protocol: paper (default; Table 1, about 26 min on 2 cores for all "
                        "seven methods), quick (<= 10 min on 2 cores), paper-one-to-one "
                        "(Table 2), multi (the two-input plant), smoke (plumbing check); "
                        "'koopman-place profiles' describes them")
    r.add_argument("--systems", nargs="+", metavar="SYSTEM", choices=sorted(SYSTEMS),
                   help="subset of systems (default: the profile's, the paper's four for "
                        "Table 1)")
    r.add_argument("--methods", nargs="+", type=_method, metavar="METHOD",
                   help="subset of methods: ours (= koopman), sl, sn, rl, linearize, pathwise, "
                        "rl-pathwise, or any registered one (default: all)")
    r.add_argument("--targets", nargs="+", type=_target, metavar="ABS:ARG",
                   help="targets as |lambda|:arg lambda (default: the paper's six)")
    r.add_argument("--seeds", type=_positive_int, metavar="N", help="experiments per cell (seeds 0..N-1; "
                                                          "default: the profile's)")
    r.add_argument("--eval-runs", type=_positive_int, metavar="N",
                   help="evaluation runs per experiment (default: the profile's, 50)")
    r.add_argument("--set", dest="settings", action="append", type=_setting, default=[],
                   metavar="KEY=VALUE", help="override a DesignOptions field, e.g. "
                                             "--set max_epochs=2000 (repeatable)")
    r.add_argument("--out", metavar="DIR", help="results folder (default: results/<profile>)")
    r.add_argument("--engine", choices=["local", "dask"], default="local",
                   help="local process pool (default) or a Dask cluster")
    r.add_argument("--address", metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://10.0.0.1:8786 (engine dask; without "
                        "it a local Dask cluster is started)")
    r.add_argument("--workers", type=_positive_int, metavar="N",
                   help="local worker processes (default: the number of cores); 1 runs in this "
                        "process")
    r.add_argument("--seeds-per-unit", type=_positive_int, metavar="N",
                   help="seeds trained together in one task unit (default: the profile's)")
    r.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    r.add_argument("--no-shared-dir", action="store_true",
                   help="Dask workers cannot see DIR: send results back to this process")
    r.add_argument("--no-report", action="store_true",
                   help="do not write table.md and RESULTS.md at the end")
    r.add_argument("--no-figures", action="store_true", help="do not draw the figures at the end")
    r.add_argument("--quiet", action="store_true", help="no progress bar and no per-run lines")

    t = sub.add_parser("table", help="build Table 1 from stored results",
                       description="Print Table 1 (per system; ours beside the paper's) from the "
                                   "results in DIR, and optionally write RESULTS.md.")
    t.add_argument("dir", metavar="DIR")
    t.add_argument("--format", choices=["markdown", "latex", "csv"], default="markdown")
    t.add_argument("--out", metavar="FILE", help="write the table here instead of stdout")
    t.add_argument("--no-paper", action="store_true", help="omit the paper's values")
    t.add_argument("--no-summary", action="store_true",
                   help="markdown: omit the summary (bold counts, rows worse than the paper)")
    t.add_argument("--profile", metavar="NAME", help="use only the results of this profile")
    t.add_argument("--results-md", metavar="FILE",
                   help="also write the full RESULTS.md document to FILE")
    t.add_argument("--one-to-one", metavar="DIR2", dest="one_to_one",
                   help="RESULTS.md: add Table 2 from the results of the one-to-one sweep "
                        "(profile paper-one-to-one) in DIR2")
    t.add_argument("--multi-input", metavar="DIR3", dest="multi",
                   help="RESULTS.md: add the multi-input table from the results in DIR3 "
                        "(profile multi)")
    t.add_argument("--previous", metavar="DIR4",
                   help="RESULTS.md: compare Table 1 with an earlier sweep of the same protocol "
                        "in DIR4 (cells that moved beyond 2 standard errors)")
    t.add_argument("--discussion", metavar="FILE",
                   help="human-written discussion copied into RESULTS.md (default: "
                        "DIR/discussion.md, if it exists)")

    f = sub.add_parser("figures", help="draw Figures 2 and 3 (PNG and PDF)")
    f.add_argument("dir", metavar="DIR")
    f.add_argument("--out", metavar="FOLDER", help="output folder (default: DIR/figures)")

    sub.add_parser("profiles", help="list the sweep profiles")

    e = sub.add_parser("export", help="deploy a saved controller as C, ONNX or a CasADi Function",
                       description="Export a controller saved with ctrl.save() (e.g. DIR/"
                                   "controllers/*.npz of a sweep) for deployment.")
    e.add_argument("controller", metavar="CONTROLLER.npz")
    route = e.add_mutually_exclusive_group(required=True)
    route.add_argument("--c", metavar="DIR", help="write NAME.c and NAME.h (C99, libm only) "
                                                  "into DIR (created if missing)")
    route.add_argument("--onnx", metavar="FILE", help="write a float64 ONNX model")
    route.add_argument("--casadi", metavar="FILE",
                       help="save a casadi.Function (load with casadi.Function.load)")
    e.add_argument("--name", default="controller",
                   help="C symbol prefix and file name, or the CasADi Function name "
                        "(default: controller)")
    return p


def _command_line(argv):
    return "koopman-place " + " ".join(shlex.quote(a) for a in argv)


def _write(path, text):
    from .experiments import write_atomic
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    write_atomic(path, text)


def _report(out, profile=None, command=None):
    from .experiments import report as results_report, tables
    rows = tables.table_rows(tables.read_records(out), profile=profile)
    table = tables.format_markdown(rows)
    _write(os.path.join(out, "table.md"), table)
    regen = command or f"koopman-place table {shlex.quote(out)} --results-md " \
                       f"{shlex.quote(os.path.join(out, 'RESULTS.md'))}"
    _write(os.path.join(out, "RESULTS.md"),
           results_report.results_markdown(out, command=regen, profile=profile))
    return table


def _reproduce(args, argv):
    from .experiments import get_profile, run_sweep
    from .options import DesignOptions
    profile = get_profile(args.profile)
    options = dict(args.settings)
    if options:
        try:
            DesignOptions.from_kwargs(**{**profile.options, **options})
        except (TypeError, ValueError) as exc:
            print(f"koopman-place: error: --set: {exc}", file=sys.stderr)
            return 2
    out = args.out or os.path.join("results", profile.name)
    report = run_sweep(out, profile, systems=args.systems, methods=args.methods,
                       targets=args.targets, n_seeds=args.seeds, options=options or None,
                       n_eval_runs=args.eval_runs, seeds_per_unit=args.seeds_per_unit,
                       engine=args.engine, address=args.address, workers=args.workers,
                       retry_failed=args.retry_failed, shared_dir=not args.no_shared_dir,
                       progress=not args.quiet, log=not args.quiet,
                       command=_command_line(argv))
    print(f"sweep: {report.n_ok} runs finished, {report.n_failed} failed, {report.n_skipped} "
          f"already done, {report.n_lost} lost, in {report.wall_time:.1f} s -> {report.out}",
          file=sys.stderr)
    for err in report.errors:
        print(f"  unit lost: {err}", file=sys.stderr)
    if not args.no_report:
        print(_report(report.out))
    if not args.no_figures:
        from .experiments.figures import make_figures
        try:
            paths = make_figures(report.out, systems=args.systems)
            print(f"figures: {', '.join(paths)}", file=sys.stderr)
        except Exception as exc:      # figures must not hide a finished sweep
            print(f"koopman-place: figures failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    if report.n_lost:
        print("some task units did not finish; run the same command again to resume",
              file=sys.stderr)
        return 1
    if report.n_failed:
        print("some runs failed (see RESULTS.md / the result files); rerun with --retry-failed "
              "to try them again", file=sys.stderr)
        return 1
    return 0


def _table(args):
    from .experiments import report as results_report, tables
    if not os.path.isdir(os.path.join(args.dir, "runs")):
        print(f"koopman-place: error: {args.dir} holds no results (no runs/ folder)",
              file=sys.stderr)
        return 2
    try:
        rows = tables.table_rows(tables.read_records(args.dir), paper=not args.no_paper,
                                 profile=args.profile)
    except ValueError as exc:
        print(f"koopman-place: error: {exc}", file=sys.stderr)
        return 2
    text = tables.format_table(rows, args.format, paper=not args.no_paper)
    if args.format == "markdown" and not args.no_paper and not args.no_summary:
        text += "\n## Summary\n\n" + "\n".join(
            tables.summary_lines(tables.comparison_summary(rows))) + "\n"
    if args.out:
        _write(args.out, text)
    else:
        sys.stdout.write(text)
    if args.results_md:
        cmd = (f"koopman-place table {shlex.quote(args.dir)} --results-md "
               f"{shlex.quote(args.results_md)}"
               + (f" --one-to-one {shlex.quote(args.one_to_one)}" if args.one_to_one else "")
               + (f" --multi-input {shlex.quote(args.multi)}" if args.multi else "")
               + (f" --previous {shlex.quote(args.previous)}" if args.previous else "")
               + (f" --discussion {shlex.quote(args.discussion)}" if args.discussion else "")
               + (f" --profile {shlex.quote(args.profile)}" if args.profile else ""))
        for extra in (args.one_to_one, args.multi, args.previous):
            if extra is not None and not os.path.isdir(os.path.join(extra, "runs")):
                print(f"koopman-place: error: {extra} holds no results (no runs/ folder)",
                      file=sys.stderr)
                return 2
        _write(args.results_md, results_report.results_markdown(
            args.dir, discussion=args.discussion, command=cmd, profile=args.profile,
            one_to_one=args.one_to_one, multi=args.multi, previous=args.previous))
    return 0


def _figures(args):
    from .experiments.figures import make_figures
    for path in make_figures(args.dir, args.out):
        print(path)
    return 0


def _profiles():
    from .experiments import PROFILES
    for name, p in PROFILES.items():
        opts = ", ".join(f"{k}={v}" for k, v in p.options.items()) or "DesignOptions defaults"
        print(f"{name}: {p.description}\n    seeds={p.n_seeds} eval_runs={p.n_eval_runs} "
              f"seeds_per_unit={p.seeds_per_unit}; {opts}")
    return 0


def _export(args):
    from . import export, load_controller
    try:
        ctrl = load_controller(args.controller)
        if args.c is not None:
            os.makedirs(args.c, exist_ok=True)
            paths = export.export_c(ctrl, args.c, name=args.name)
        elif args.onnx is not None:
            paths = [export.export_onnx(ctrl, args.onnx)]
        else:
            paths = [export.save_casadi(ctrl, args.casadi, name=args.name)]
    except (ValueError, TypeError, OSError, ImportError) as exc:
        print(f"koopman-place: error: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def _terminate(signum, frame):
    # SIGTERM as Ctrl-C: the sweep shuts its workers down; finished runs are on disk.
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv=None):
    """Entry point of ``koopman-place`` and ``python -m koopman_place``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.command == "table":
        return _table(args)
    if args.command == "figures":
        return _figures(args)
    if args.command == "profiles":
        return _profiles()
    if args.command == "export":
        return _export(args)
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return _reproduce(args, argv)
    except KeyboardInterrupt:
        print("\ninterrupted: finished runs are saved; run the same command again to resume",
              file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
