"""Comparisons behind RESULTS.md: method against method, seed robustness, degenerate runs.

Every function reads the rows of :func:`~koopman_place.experiments.tables.table_rows`
or the run records, and returns plain data; the ``*_lines`` functions turn it
into Markdown.
"""

import numpy as np

from .tables import METHOD_LABELS, SYSTEM_LABELS, _record_tkey

__all__ = ["versus", "versus_lines", "seed_robustness", "seed_robustness_lines",
           "degenerate_summary", "degenerate_lines", "bold_count", "compare_sweeps",
           "compare_lines"]


def _label(m):
    return METHOD_LABELS.get(m, m)


def _row_label(r):
    return f"{SYSTEM_LABELS.get(r.system, r.system)} {r.target_label}"


def bold_count(rows, method):
    """``(bold rows, rows where the method has results)``."""
    have = [r for r in rows if method in r.cells and r.cells[method].n]
    return sum(bool(r.cells[method].bold) for r in have), len(have)


def versus(rows, a, b):
    """Rows where method `a`'s mean is at or below `b`'s, and the others with a z-score.

    Returns
    -------
    dict
        ``n`` (rows with both), ``at_or_below`` (count), ``worse``: list of
        ``(row label, mean a, mean b, z)`` with ``z = (a - b) / sqrt(se_a^2 + se_b^2)``.
    """
    both = [r for r in rows if r.cells.get(a) is not None and r.cells.get(b) is not None
            and r.cells[a].n and r.cells[b].n]
    worse = []
    for r in both:
        ca, cb = r.cells[a], r.cells[b]
        if ca.mean > cb.mean:
            se = np.hypot(np.nan_to_num(ca.se), np.nan_to_num(cb.se))
            worse.append((_row_label(r), ca.mean, cb.mean,
                          (ca.mean - cb.mean) / se if se > 0 else np.inf))
    return {"a": a, "b": b, "n": len(both), "at_or_below": len(both) - len(worse),
            "worse": worse}


def versus_lines(result):
    """Markdown lines of :func:`versus`."""
    a, b = _label(result["a"]), _label(result["b"])
    if not result["n"]:
        return [f"- {a} vs {b}: no rows with both."]
    L = [f"- **{a} at or below {b} in {result['at_or_below']} of {result['n']} rows**"
         + (":" if result["worse"] else ".")]
    for label, ma, mb, z in result["worse"]:
        zt = "inf" if not np.isfinite(z) else f"{z:.1f}"
        L.append(f"  - {label}: {a} {ma:.4f} vs {b} {mb:.4f} (z = {zt}"
                 f"{', beyond 2 SE' if z > 2 else ', within 2 SE'})")
    return L


def seed_robustness(records, method, profile=None, factor=2.0):
    """Seeds whose error exceeds `factor` times the median of their row, and whether they were flagged.

    Returns
    -------
    dict
        ``n_rows``, ``n_seeds`` (seed results looked at), ``outliers``: list of
        ``(system, target key, seed, mae, row median, flag)``; ``n_flagged``
        of them carry a training flag (a warning was given at design time).
    """
    by_row = {}
    for rec in records:
        if (rec.get("status") != "ok" or rec.get("method") != method
                or (profile is not None and rec.get("profile") != profile)):
            continue
        key = (rec["system"],) + _record_tkey(rec["target"])
        by_row.setdefault(key, []).append(rec)
    outliers = []
    n_seeds = 0
    for key, recs in by_row.items():
        maes = np.array([r["mae"] for r in recs], dtype=float)
        med = float(np.median(maes))
        n_seeds += len(recs)
        for r, m in zip(recs, maes):
            if m > factor * med:
                outliers.append((key[0], key[1:], int(r["seed"]), float(m), med, r.get("flag")))
    return {"method": method, "factor": factor, "n_rows": len(by_row), "n_seeds": n_seeds,
            "outliers": sorted(outliers, key=lambda o: -o[3] / max(o[4], 1e-300)),
            "n_flagged": sum(o[5] is not None for o in outliers)}


def seed_robustness_lines(result, most=12):
    """Markdown lines of :func:`seed_robustness`."""
    m = _label(result["method"])
    out = result["outliers"]
    if not result["n_seeds"]:
        return [f"- {m}: no finished runs."]
    L = [f"- **{m}: {len(out)} of {result['n_seeds']} seed results are worse than "
         f"{result['factor']:g}x their row's median** ({result['n_flagged']} of them flagged by a "
         f"design-time warning)" + (":" if out else ".")]
    for system, t, seed, mae, med, flag in out[:most]:
        tl = ", ".join(f"{a:.2f}/{g:.1f}" for a, g in zip(t[::2], t[1::2]))
        L.append(f"  - {SYSTEM_LABELS.get(system, system)} {tl} seed {seed}: {mae:.4f} "
                 f"(median {med:.4f}, {mae / med:.1f}x){' — flagged: ' + flag if flag else ''}")
    if len(out) > most:
        L.append(f"  - … and {len(out) - most} more")
    return L


def degenerate_summary(records, methods, profile=None):
    """Share of evaluation runs that are constant or saturated, per (system, method).

    Returns
    -------
    dict
        ``(system, method) -> (n_runs, n_constant, n_saturated)``, from the
        records that carry the counts.
    """
    out = {}
    for rec in records:
        if (rec.get("status") != "ok" or rec.get("method") not in methods
                or rec.get("n_constant") is None
                or (profile is not None and rec.get("profile") != profile)):
            continue
        n = len(rec.get("mae_runs") or []) or rec["config"]["evaluation"]["n_runs"]
        k = (rec["system"], rec["method"])
        a, c, s = out.get(k, (0, 0, 0))
        out[k] = (a + n, c + rec["n_constant"], s + rec["n_saturated"])
    return out


def degenerate_lines(summary, methods):
    """A Markdown table of :func:`degenerate_summary`: % constant / % saturated."""
    systems = []
    for s, _ in summary:
        if s not in systems:
            systems.append(s)
    methods = [m for m in methods if any((s, m) in summary for s in systems)]
    if not systems:
        return ["_No degenerate-run counts in these records._"]
    L = ["| system | " + " | ".join(_label(m) for m in methods) + " |",
         "|---|" + "|".join(":-:" for _ in methods) + "|"]
    for s in systems:
        cells = []
        for m in methods:
            if (s, m) not in summary:
                cells.append("—")
                continue
            n, c, sat = summary[(s, m)]
            cells.append(f"{100 * c / n:.0f}% / {100 * sat / n:.0f}%")
        L.append(f"| {SYSTEM_LABELS.get(s, s)} | " + " | ".join(cells) + " |")
    return L


def compare_sweeps(old_rows, new_rows, methods, bold_method="koopman"):
    """Cells of `methods` that moved between two sweeps of the same protocol.

    Parameters
    ----------
    old_rows, new_rows : list of Row
        :func:`~koopman_place.experiments.tables.table_rows` of the two sweeps.
    methods : sequence of str
        Methods to compare (those with results in both).
    bold_method : str
        The method whose bold status is tracked.

    Returns
    -------
    dict
        ``n`` (cells with both), ``beyond`` and ``within``: lists of
        ``(row label, method, old mean, new mean, z)`` for cells whose mean
        changed, by more or less than 2 combined standard errors
        (``z = (new - old) / sqrt(se_old^2 + se_new^2)``); ``bold_lost`` and
        ``bold_gained``: row labels where `bold_method` lost or gained bold.
    """
    old = {(r.system,) + (r.abs_lambda, r.arg_lambda) + tuple(r.more): r for r in old_rows}
    out = {"n": 0, "beyond": [], "within": [], "bold_lost": [], "bold_gained": [],
           "methods": list(methods), "bold_method": bold_method}
    for r in new_rows:
        o = old.get((r.system,) + (r.abs_lambda, r.arg_lambda) + tuple(r.more))
        if o is None:
            continue
        for m in methods:
            cn, co = r.cells.get(m), o.cells.get(m)
            if cn is None or co is None or not cn.n or not co.n:
                continue
            out["n"] += 1
            se = np.hypot(np.nan_to_num(cn.se), np.nan_to_num(co.se))
            z = (cn.mean - co.mean) / se if se > 0 else (0.0 if cn.mean == co.mean else np.inf)
            entry = (_row_label(r), m, co.mean, cn.mean, z)
            if abs(z) > 2:
                out["beyond"].append(entry)
            elif cn.mean != co.mean:
                out["within"].append(entry)
            if m == bold_method and co.bold != cn.bold:
                out["bold_lost" if co.bold else "bold_gained"].append(_row_label(r))
    return out


def compare_lines(result, old_label="the previous sweep"):
    """Markdown lines of :func:`compare_sweeps`."""
    b = _label(result["bold_method"])
    L = [f"- Cells compared with {old_label}: {result['n']} "
         f"({', '.join(_label(m) for m in result['methods'])}).",
         f"- **Beyond 2 combined standard errors: {len(result['beyond'])}**"
         + (":" if result["beyond"] else "."),]
    for label, m, mo, mn, z in sorted(result["beyond"], key=lambda e: -abs(e[4])):
        zt = "inf" if not np.isfinite(z) else f"{z:+.1f}"
        L.append(f"  - {label}, {_label(m)}: {mo:.4f} -> {mn:.4f} (z = {zt})")
    L.append(f"- Within 2 standard errors but changed: {len(result['within'])}.")
    L.append(f"- {b} lost bold in {len(result['bold_lost'])} rows"
             + (f" ({'; '.join(result['bold_lost'])})" if result["bold_lost"] else "")
             + f", gained it in {len(result['bold_gained'])}"
             + (f" ({'; '.join(result['bold_gained'])})" if result["bold_gained"] else "") + ".")
    return L
