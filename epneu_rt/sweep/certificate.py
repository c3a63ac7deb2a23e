"""The robustness certificate of a sweep with bounds: the pass fraction with its 95 % interval,
the worst runs each with the ``epneu-run`` line that reproduces it, the drawn keys ranked by
how strongly they go with the metric, and a pass/fail figure over the two that matter most.

A run passes when it exited 0 and every bound of the spec holds (``bounds``; a missing or
non-finite value fails): the same ``pass`` column as the table. The interval is the
Clopper-Pearson ("exact") binomial interval over the completed runs: its coverage is at least
the stated confidence for every true pass fraction, where Wilson's is only about it on
average, and for 1000 of 1000 passing it says ``>= 99.63 %`` rather than a point. Runs the
engine lost are not evidence either way: they are counted apart (and the sweep exits 1).
"""
from __future__ import annotations

import math
import os
import shlex

CONFIDENCE = 0.95


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The two-sided Clopper-Pearson interval (low, high) for k successes in n trials:
    the ``alpha/2`` and ``1 - alpha/2`` quantiles of Beta(k, n - k + 1) and Beta(k + 1, n - k),
    0 and 1 at the ends (k = 0, k = n)."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    from scipy.stats import beta

    alpha = 1.0 - confidence
    low = 0.0 if k == 0 else float(beta.ppf(alpha / 2.0, k, n - k + 1))
    high = 1.0 if k == n else float(beta.ppf(1.0 - alpha / 2.0, k + 1, n - k))
    return low, high


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def rank_correlations(ls, rows: list[dict], metric: str) -> list[tuple[str, float, int]]:
    """[(drawn key, Spearman's rho with the metric, runs used)], strongest |rho| first: the
    numeric draw keys, over the runs where both the key and the metric are finite numbers.
    A key that does not vary, or fewer than 3 runs, is left out."""
    from scipy.stats import spearmanr

    spec = ls.spec
    out = []
    for key in (spec.draws.keys if spec.draws else ()):
        pairs = [(r.get(key), r.get(metric)) for r in rows]
        pairs = [(x, y) for x, y in pairs if _finite(x) and _finite(y)]
        if len(pairs) < 3 or len({x for x, _ in pairs}) < 2 or len({y for _, y in pairs}) < 2:
            continue
        rho = spearmanr([x for x, _ in pairs], [y for _, y in pairs]).statistic
        if math.isfinite(rho):
            out.append((key, float(rho), len(pairs)))
    out.sort(key=lambda t: -abs(t[1]))
    return out


def reproduce_line(ls, run, summary_path: str | None = None) -> str:
    """The ``epneu-run`` command line that is this run (the sweep's row equals its summary):
    ``--config BASE --fast --no-record --set K=JSON ...``, shell-quoted."""
    args = ["epneu-run"]
    if ls.base is not None:
        base = ls.base
        rel = os.path.relpath(base)
        args += ["--config", rel if not rel.startswith("..") else base]
    args += ["--fast", "--no-record"]
    if summary_path:
        args += ["--summary", summary_path]
    for s in run.sets:
        args += ["--set", s]
    return " ".join(shlex.quote(a) for a in args)


def worst_runs(ls, rows: list[dict], metric: str, k: int) -> list[dict]:
    """The k worst rows for a certificate: the failed runs without a value of the metric
    first (refused at arming, an error), then by the metric (the spec's worst direction)."""
    no_value = [r for r in rows if not _finite(r.get(metric)) and r.get("status") != "lost"]
    ranked = sorted((r for r in rows if _finite(r.get(metric))), key=lambda r: r[metric],
                    reverse=ls.spec.worst_is_max)
    return (no_value + ranked)[:k]


def text(ls, rows: list[dict], runs_by_id: dict | None, fmt) -> list[str]:
    """The certificate's lines of the printed summary (a spec with bounds)."""
    spec = ls.spec
    done = [r for r in rows if r.get("status") != "lost"]
    lost = len(rows) - len(done)
    n = len(done)
    if not spec.bounds or n == 0:
        return []
    npass = sum(1 for r in done if r.get("pass"))
    lo, hi = clopper_pearson(npass, n)
    rule = " and ".join(["exit 0", *(str(b) for b in spec.parsed_bounds)])
    lines = [f"  certificate: {npass}/{n} runs pass ({100.0 * npass / n:.1f} %), "
             f"{100 * CONFIDENCE:.0f} % interval [{100 * lo:.2f} %, {100 * hi:.2f} %] (Clopper-Pearson); "
             f"pass = {rule}" + (f"; {lost} run(s) lost by the engine, not counted" if lost else "")]
    metric = spec.report_metric
    c = next((c for c in spec.collected if c.key == metric), None)
    params = list(spec.grid) + list(spec.draws.keys if spec.draws else ())
    worst = worst_runs(ls, done, metric, spec.report.rows)
    if worst:
        lines.append(f"  worst {len(worst)} (no value first, then by {metric}), each as the epneu-run that is it:")
    for r in worst:
        p = ", ".join(f"{k}={fmt(r.get(k))}" for k in params)
        val = (fmt(r.get(metric), c) + (f" ({c.label})" if c is not None and c.label else "")
               if _finite(r.get(metric)) else f"none (exit {r.get('exit_code')}: {r.get('error')})")
        lines.append(f"    {r['run_id']}  {metric} = {val}  {'pass' if r.get('pass') else 'FAIL'}  [{p}]")
        run = (runs_by_id or {}).get(r["run_id"])
        if run is not None:
            lines.append(f"      {reproduce_line(ls, run)}")
    ranks = rank_correlations(ls, done, metric)
    if ranks:
        lines.append(f"  what goes with {metric} (Spearman's rho over the draws): "
                     + ", ".join(f"{k} {rho:+.2f}" for k, rho, _ in ranks))
    return lines


def figure(ls, rows: list[dict], out: str) -> str | None:
    """``certificate.png``: every run as a point over the two drawn keys with the strongest rank
    correlation with the metric, pass and fail marked; None without two such keys."""
    from .results import _plt

    spec = ls.spec
    metric = spec.report_metric
    done = [r for r in rows if r.get("status") != "lost"]
    ranks = rank_correlations(ls, done, metric)
    if not spec.bounds or len(ranks) < 2:
        return None
    (kx, rx, _), (ky, ry, _) = ranks[0], ranks[1]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    ok = [r for r in done if r.get("pass") and _finite(r.get(kx)) and _finite(r.get(ky))]
    bad = [r for r in done if not r.get("pass") and _finite(r.get(kx)) and _finite(r.get(ky))]
    ax.scatter([r[kx] for r in ok], [r[ky] for r in ok], s=12, c="tab:green", marker="o", alpha=0.7,
               label=f"pass ({len(ok)})")
    ax.scatter([r[kx] for r in bad], [r[ky] for r in bad], s=28, c="tab:red", marker="x",
               label=f"fail ({len(bad)})")
    ax.set_xlabel(f"{kx} (rho {rx:+.2f})")
    ax.set_ylabel(f"{ky} (rho {ry:+.2f})")
    npass = sum(1 for r in done if r.get("pass"))
    lo, hi = clopper_pearson(npass, len(done))
    ax.set_title(f"{ls.name}: {npass}/{len(done)} pass, 95 % [{100 * lo:.1f}, {100 * hi:.1f}] %\n"
                 f"the two drawn keys that go most with {metric}", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path = os.path.join(out, "certificate.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
