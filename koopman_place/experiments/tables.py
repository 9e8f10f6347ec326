"""Table 1 from stored sweep results: per system, mean +- SE per method, beside the paper's.

The statistics are those of the paper: for each (system, target, method),
each experiment (seed) contributes the mean of its 50 evaluation errors;
the table shows the mean of these over seeds and its standard error
``std(ddof=1) / sqrt(n)``. A cell is bold when its method is the best (lowest
mean) of the row, or is not different from the best by a paired t-test
(:func:`scipy.stats.ttest_rel`, paired by seed, two-sided) at 5%; a p-value
of NaN (fewer than two common seeds, or identical differences) counts as
not different. The paper's published values (package data
``koopman_place/data/table1.csv``) are shown beside ours.

Examples
--------
>>> from koopman_place.experiments import tables
>>> rows = tables.table_rows(tables.read_records("results/quick"))   # doctest: +SKIP
>>> print(tables.format_markdown(rows))                              # doctest: +SKIP
"""

import csv
import dataclasses
import io
import warnings
from importlib import resources

import numpy as np

from .profiles import TARGETS
from .store import read_records

__all__ = ["METHOD_ORDER", "METHOD_LABELS", "SYSTEM_LABELS", "Cell", "Row", "load_paper_table",
           "table_rows", "format_markdown", "format_latex", "format_csv", "format_table",
           "comparison_summary", "summary_lines", "read_records", "MODEL_BASED_ORDER"]

#: Column order of Table 1: the paper's four methods, then the textbook linearisation design.
METHOD_ORDER = ("koopman", "sl", "sn", "rl", "linearize")
#: Columns of the model-based table: the pathwise learners beside the textbook design and ours.
MODEL_BASED_ORDER = ("pathwise", "rl-pathwise", "linearize", "koopman")
METHOD_LABELS = {"koopman": "Ours", "sl": "SL", "sn": "SN", "rl": "RL", "linearize": "LIN",
                 "pathwise": "Ours-PW", "rl-pathwise": "RL-PW"}
SYSTEM_LABELS = {"vanderpol": "Van der Pol", "fitzhugh_nagumo": "FitzHugh-Nagumo",
                 "duffing": "Duffing", "rossler": "Rossler",
                 "coupled_oscillators": "Coupled oscillators"}
_PAPER_METHOD = {"koopman": "ours", "sl": "sl", "sn": "sn", "rl": "rl"}
_SYSTEM_ORDER = ("vanderpol", "fitzhugh_nagumo", "duffing", "rossler")
_BEGIN_DISCUSSION = "<!-- BEGIN DISCUSSION: human-written, read from {path}; edit that file -->"
_END_DISCUSSION = "<!-- END DISCUSSION -->"


def _tkey(abs_lambda, arg_lambda, *more):
    return tuple(round(float(v), 4) for v in (abs_lambda, arg_lambda) + tuple(more))


def _record_tkey(t):
    return _tkey(t["abs"], t["arg"], *(t.get("more") or ()))


@dataclasses.dataclass
class Cell:
    """One (system, target, method) cell: our statistics and the paper's.

    Attributes
    ----------
    mean, se : float
        Mean over seeds of the per-seed MAE, and its standard error (NaN for one seed).
    n : int
        Seeds.
    bold : bool
        Best of the row, or not different from the best (paired t-test, 5%).
    p_value : float
        p of the paired t-test against the row's best (NaN for the best itself).
    per_seed : dict
        ``seed -> MAE`` (mean over the evaluation runs).
    paper_mae, paper_se : float or None
    paper_bold : bool or None
    """

    method: str
    mean: float = np.nan
    se: float = np.nan
    n: int = 0
    bold: bool = False
    p_value: float = np.nan
    per_seed: dict = dataclasses.field(default_factory=dict)
    paper_mae: object = None
    paper_se: object = None
    paper_bold: object = None


@dataclasses.dataclass
class Row:
    """One target of one system: ``cells[method]`` for every method of METHOD_ORDER."""

    system: str
    abs_lambda: float
    arg_lambda: float
    cells: dict
    more: tuple = ()

    @property
    def target_label(self):
        """``|lambda| / arg lambda`` of each pair of the target."""
        v = (self.abs_lambda, self.arg_lambda) + tuple(self.more)
        return ", ".join(f"{a:.2f}/{g:.1f}" for a, g in zip(v[::2], v[1::2]))

    @property
    def best(self):
        have = [c for c in self.cells.values() if c.n > 0 and np.isfinite(c.mean)]
        return min(have, key=lambda c: c.mean).method if have else None


def load_paper_table():
    """The paper's Table 1: ``(system, |lambda|, arg lambda, method) -> (mae, se, bold)``.

    Methods are named as in this package (``"koopman"`` for the paper's "Ours").
    """
    text = resources.files("koopman_place").joinpath("data", "table1.csv").read_text()
    back = {v: k for k, v in _PAPER_METHOD.items()}
    table = {}
    for row in csv.DictReader(io.StringIO(text)):
        key = (row["system"],) + _tkey(row["abs_lambda"], row["arg_lambda"]) \
            + (back[row["method"]],)
        table[key] = (float(row["mae"]), float(row["se"]), row["bold"].strip() == "1")
    return table


def _collect(records, profile=None, metric="mae"):
    """``(system, abs, arg, ...) -> method -> seed -> value of metric`` from the finished records."""
    data, origin = {}, {}
    for rec in records:
        if rec.get("status") != "ok" or (profile is not None and rec.get("profile") != profile):
            continue
        t = rec["target"]
        key = (rec["system"],) + _record_tkey(t)
        seeds = data.setdefault(key, {}).setdefault(rec["method"], {})
        seed = int(rec["seed"])
        if seed in seeds:
            other = origin[key + (rec["method"], seed)]
            raise ValueError(
                f"two finished results for {rec['system']} {rec['method']} target {t} seed "
                f"{seed} with different configurations ({other} and {rec['id']}): the folder "
                f"mixes sweeps; select one with profile=... (--profile) or use separate folders")
        mae = rec.get(metric)
        seeds[seed] = np.nan if mae is None else float(mae)
        origin[key + (rec["method"], seed)] = rec["id"]
    return data


def _ttest_rel(a, b):
    from scipy import stats
    if len(a) < 2:
        return np.nan
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        return float(stats.ttest_rel(a, b).pvalue)


def table_rows(records, *, alpha=0.05, paper=True, profile=None, methods=METHOD_ORDER,
               metric="mae"):
    """Table 1 rows from run records (see :func:`koopman_place.experiments.read_records`).

    Parameters
    ----------
    records : list of dict
    alpha : float, default 0.05
        Level of the paired t-test for bold.
    paper : bool, default True
        Attach the paper's published values.
    profile : str, optional
        Use only the records of this profile.
    methods : sequence of str
        Columns, in order; bold is decided among them.
    metric : str
        Record field: ``"mae"`` (the error the run was trained and evaluated
        with), ``"mae_nearest"`` or ``"mae_one_to_one"``.

    Returns
    -------
    list of Row
        Ordered by system (paper order) and target (paper order, others after).
    """
    data = _collect(records, profile, metric)
    ref = load_paper_table() if paper else {}
    target_order = {_tkey(*t): i for i, t in enumerate(TARGETS)}
    keys = sorted(data, key=lambda k: (_SYSTEM_ORDER.index(k[0]) if k[0] in _SYSTEM_ORDER
                                       else len(_SYSTEM_ORDER), k[0],
                                       target_order.get(k[1:], len(target_order)), k[1:]))
    rows = []
    for key in keys:
        cells = {}
        for m in methods:
            per_seed = data[key].get(m, {})
            vals = np.array([v for v in per_seed.values() if np.isfinite(v)])
            c = Cell(m, per_seed=dict(sorted(per_seed.items())), n=len(vals))
            if len(vals):
                c.mean = float(vals.mean())
                c.se = float(vals.std(ddof=1) / np.sqrt(len(vals))) if len(vals) > 1 else np.nan
            if (key + (m,)) in ref:
                c.paper_mae, c.paper_se, c.paper_bold = ref[key + (m,)]
            cells[m] = c
        row = Row(key[0], key[1], key[2], cells, tuple(key[3:]))
        best = row.best
        for m, c in cells.items():
            if c.n == 0 or best is None:
                continue
            if m == best:
                c.bold = True
                continue
            b = cells[best].per_seed
            common = [s for s in c.per_seed if s in b and np.isfinite(c.per_seed[s])
                      and np.isfinite(b[s])]
            c.p_value = _ttest_rel([c.per_seed[s] for s in common], [b[s] for s in common])
            c.bold = not (c.p_value < alpha)      # NaN counts as not different
        rows.append(row)
    return rows


# --------------------------------------------------------------- formats

def _num(x, digits=3):
    return "nan" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _n_seeds(rows):
    ns = sorted({c.n for r in rows for c in r.cells.values() if c.n})
    return ns


def _md_cell(c, paper, n_max):
    if c.n == 0:
        ours = "—"
    else:
        ours = f"{_num(c.mean)} ± {_num(c.se)}"
        if c.bold:
            ours = f"**{ours}**"
        if c.n < n_max:
            ours += f" [n={c.n}]"
    if paper and c.paper_mae is not None:
        ref = f"{c.paper_mae:.3f} ± {c.paper_se:.3f}"
        ours += f" ({'**' + ref + '**' if c.paper_bold else ref})"
    return ours


def _by_system(rows):
    out = {}
    for r in rows:
        out.setdefault(r.system, []).append(r)
    return out


def format_markdown(rows, paper=True, heading_level=3, legend=True):
    """Markdown tables, one per system, in the paper's layout.

    Each cell is ``mean ± SE`` over seeds (bold as defined in the module
    docstring), then the paper's value in parentheses (bold as published).
    """
    if not rows:
        return "_No finished runs._\n"
    methods = list(rows[0].cells)
    ns = _n_seeds(rows)
    n_max = max(ns) if ns else 0
    parts = []
    if legend:
        seeds = f"{n_max} seeds" if len(ns) <= 1 else f"{min(ns)}-{n_max} seeds"
        text = (f"Mean absolute eigenvalue error ± standard error over {seeds} (each seed: mean "
                f"over its evaluation runs). **Bold**: the best, or not different from it by a "
                f"paired t-test over seeds at 5%.")
        if paper:
            text += " In parentheses: the paper's Table 1 (bold as published)."
        parts.append(text + "\n")
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, (system, srows) in enumerate(_by_system(rows).items()):
        head = "#" * heading_level
        parts.append(f"{head} ({letters[i % 26]}) {SYSTEM_LABELS.get(system, system)}\n")
        multi = any(r.more for r in srows)
        head = "| targets (\\|λ\\|/arg λ) | " if multi else "| \\|λ\\| | arg λ | "
        lines = [head + " | ".join(METHOD_LABELS.get(m, m) for m in methods) + " |",
                 ("|:--|" if multi else "|---:|---:|") + "|".join(":--" for _ in methods) + "|"]
        for r in srows:
            cells = " | ".join(_md_cell(r.cells[m], paper, n_max) for m in methods)
            lead = f"| {r.target_label} |" if multi else f"| {r.abs_lambda:.2f} | {r.arg_lambda:.1f} |"
            lines.append(f"{lead} {cells} |")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def _tex_value(mean, se, bold):
    text = f"{_num(mean)}$\\pm${_num(se)}"
    return f"{{\\bfseries {text}}}" if bold else text


def format_latex(rows, paper=True):
    """LaTeX (booktabs) tables, one tabular per system, in one ``table`` environment.

    With `paper`, each method has two sub-columns: ours and the paper's.
    """
    methods = list(rows[0].cells) if rows else list(METHOD_ORDER)
    ns = _n_seeds(rows)
    per = 2 if paper else 1
    lines = ["% Generated by `koopman-place table`; do not edit the numbers by hand.",
             "% Needs \\usepackage{booktabs}.",
             "\\begin{table}[t]", "  \\centering",
             f"  \\caption{{Mean absolute errors of eigenvalues and standard errors over "
             f"{max(ns) if ns else 0} experiments. Bold: not different from the best at the 5\\% "
             f"level by a paired t-test." + (" Paper: Iwata \\& Kawahara, Table 1." if paper
                                            else "") + "}",
             "  \\small"]
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, (system, srows) in enumerate(_by_system(rows).items()):
        lines.append(f"  ({letters[i % 26]}) {SYSTEM_LABELS.get(system, system)}\\\\[2pt]")
        lines.append("  \\begin{tabular}{rr" + "l" * (per * len(methods)) + "}")
        lines.append("    \\toprule")
        if paper:
            lines.append("    & & " + " & ".join(f"\\multicolumn{{2}}{{c}}{{{METHOD_LABELS[m]}}}"
                                                   for m in methods) + " \\\\")
            lines.append("    " + "".join(f"\\cmidrule(lr){{{3 + 2 * j}-{4 + 2 * j}}}"
                                          for j in range(len(methods))))
            lines.append("    $|\\lambda|$ & $\\arg\\lambda$ & "
                         + " & ".join("ours & paper" for _ in methods) + " \\\\")
        else:
            lines.append("    $|\\lambda|$ & $\\arg\\lambda$ & "
                         + " & ".join(METHOD_LABELS[m] for m in methods) + " \\\\")
        lines.append("    \\midrule")
        for r in srows:
            vals = []
            for m in methods:
                c = r.cells[m]
                vals.append(_tex_value(c.mean, c.se, c.bold) if c.n else "--")
                if paper:
                    vals.append(_tex_value(c.paper_mae, c.paper_se, c.paper_bold)
                                if c.paper_mae is not None else "--")
            lines.append(f"    {r.abs_lambda:.2f} & {r.arg_lambda:.1f} & " + " & ".join(vals)
                         + " \\\\")
        lines.append("    \\bottomrule")
        lines.append("  \\end{tabular}")
        lines.append("  \\medskip")
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def format_csv(rows):
    """Long-format CSV: one line per (system, target, method), ours and the paper's."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["system", "abs_lambda", "arg_lambda", "method", "mae", "se", "n_seeds", "bold",
                "p_value", "paper_mae", "paper_se", "paper_bold"])

    def g(x):
        return "" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.6g}"

    for r in rows:
        for m, c in r.cells.items():
            w.writerow([r.system, f"{r.abs_lambda:.2f}", f"{r.arg_lambda:.1f}", m, g(c.mean),
                        g(c.se), c.n, int(c.bold) if c.n else "", g(c.p_value),
                        g(c.paper_mae), g(c.paper_se),
                        "" if c.paper_bold is None else int(c.paper_bold)])
    return buf.getvalue()


def format_table(rows, fmt="markdown", paper=True):
    """Dispatch to :func:`format_markdown`, :func:`format_latex` or :func:`format_csv`."""
    if fmt == "markdown":
        return format_markdown(rows, paper=paper)
    if fmt == "latex":
        return format_latex(rows, paper=paper)
    if fmt == "csv":
        return format_csv(rows)
    raise ValueError(f"format must be 'markdown', 'latex' or 'csv', got {fmt!r}")


# ------------------------------------------------------------ comparison

def comparison_summary(rows, method="koopman"):
    """Bold counts and the rows where `method` (Ours) is worse than the paper's own number.

    Returns
    -------
    dict
        ``n_rows``; ``bold`` and ``paper_bold`` (method -> count over the rows
        present in both); ``worse_than_paper``: list of dicts (system, abs, arg,
        mean, se, paper_mae, paper_se, diff, z, beyond_2se) where our mean
        exceeds the paper's, ``z = diff / sqrt(se^2 + paper_se^2)``;
        ``cells_worse``: method -> (cells worse than the paper, cells compared).
    """
    rows_m = [r for r in rows if r.cells.get(method) is not None and r.cells[method].n]
    methods = list(rows[0].cells) if rows else []
    bold = {m: sum(bool(r.cells[m].bold) for r in rows_m if r.cells[m].n) for m in methods}
    both = [r for r in rows_m if r.cells[method].paper_mae is not None]
    paper_bold = {m: sum(bool(r.cells[m].paper_bold) for r in both) for m in methods}
    worse = []
    cells_worse = {}
    for m in methods:
        compared = [r for r in rows if r.cells[m].n and r.cells[m].paper_mae is not None]
        cells_worse[m] = (sum(r.cells[m].mean > r.cells[m].paper_mae for r in compared),
                          len(compared))
    for r in both:
        c = r.cells[method]
        if c.mean > c.paper_mae:
            diff = c.mean - c.paper_mae
            se = 0.0 if not np.isfinite(c.se) else c.se
            scale = np.hypot(se, c.paper_se)
            z = diff / scale if scale > 0 else np.inf
            worse.append({"system": r.system, "abs": r.abs_lambda, "arg": r.arg_lambda,
                          "mean": c.mean, "se": c.se, "paper_mae": c.paper_mae,
                          "paper_se": c.paper_se, "diff": diff, "z": z, "beyond_2se": z > 2})
    return {"method": method, "n_rows": len(rows_m), "n_rows_with_paper": len(both),
            "bold": bold, "paper_bold": paper_bold, "worse_than_paper": worse,
            "cells_worse": cells_worse}


def summary_lines(summary):
    """Markdown lines for a :func:`comparison_summary`: bold counts, rows worse than the paper."""
    L = []
    b, pb = summary["bold"], summary["paper_bold"]
    n, n_p = summary["n_rows"], summary["n_rows_with_paper"]
    if not n:
        return ["_No finished runs of Ours._"]
    L.append(f"- Ours is bold in {b.get('koopman', 0)} of {n} rows (the paper: "
             f"{pb.get('koopman', 0)} of {n_p} for the same rows, among its four methods).")
    L.append("- Bold counts per method, ours (paper): "
             + ", ".join(f"{METHOD_LABELS.get(m, m)} {b[m]} ({pb.get(m, 0)})" for m in b) + ".")
    cw = summary["cells_worse"]
    L.append("- Cells where our mean is above the paper's: "
             + ", ".join(f"{METHOD_LABELS.get(m, m)} {k} of {t}" for m, (k, t) in cw.items())
             + ".")
    worse = summary["worse_than_paper"]
    if not worse:
        L.append("- Ours is nowhere worse than the paper's published value.")
        return L
    n_sig = sum(w["beyond_2se"] for w in worse)
    L.append(f"- **Rows where Ours is worse than the paper's own number: {len(worse)}** "
             f"({n_sig} by more than 2 combined standard errors):\n")
    L.append("| system | \\|λ\\| | arg λ | ours | paper | difference | z | > 2 SE |")
    L.append("|---|---:|---:|---|---|---:|---:|:-:|")
    for w in worse:
        z = "inf" if not np.isfinite(w["z"]) else f"{w['z']:.1f}"
        L.append(f"| {SYSTEM_LABELS.get(w['system'], w['system'])} | {w['abs']:.2f} | "
                 f"{w['arg']:.1f} | {_num(w['mean'])} ± {_num(w['se'])} | "
                 f"{w['paper_mae']:.3f} ± {w['paper_se']:.3f} | {w['diff']:+.3f} | {z} | "
                 f"{'yes' if w['beyond_2se'] else 'no'} |")
    return L
