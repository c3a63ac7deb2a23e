"""Rows, the table (Parquet through pyarrow, and CSV), the printed summary, the figures."""
from __future__ import annotations

import json
import math
import os
from collections import Counter
from typing import Any

from .spec import LoadedSpec, Run

TABLE = "results.parquet"
CSV = "results.csv"
MARKDOWN = "table.md"
SUMMARY = "summary.txt"
FIXED_HEAD = ("run_id", "index", "draw")
FIXED_TAIL = ("pass", "exit_code", "error", "status", "wall_s", "worker")


def lookup(summary: dict | None, dotted: str) -> Any:
    """A dotted path into the summary JSON: None where it is absent."""
    x: Any = summary
    for part in dotted.split("."):
        if isinstance(x, dict) and part in x:
            x = x[part]
        elif isinstance(x, list) and part.isdigit() and int(part) < len(x):
            x = x[int(part)]
        else:
            return None
    return x


def _cell(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v, sort_keys=True)


def make_row(ls: LoadedSpec, run: Run, res: dict) -> dict:
    """One row: the run's parameters (labels), the collected metrics, pass/fail, exit code, error."""
    summary = res.get("summary")
    status = res.get("status") or "done"
    row = {"run_id": run.run_id, "index": run.index, "draw": run.draw}
    row.update({k: _cell(v) for k, v in run.labels.items()})
    metrics = {c.key: _cell(lookup(summary, c.key)) for c in ls.spec.collected}
    row.update(metrics)
    code = res.get("exit_code")
    ok = code == 0 and all(b.holds(metrics.get(b.key)) for b in ls.spec.parsed_bounds)
    row.update({"pass": bool(ok), "exit_code": code, "error": res.get("error"), "status": status,
                "wall_s": res.get("wall_s"), "worker": res.get("worker"),
                "summary_json": None if summary is None else json.dumps(summary, sort_keys=True)})
    return row


def reuse_row(ls: LoadedSpec, run: Run, old: dict) -> dict:
    """A completed row of an earlier sweep (same run id): metrics and pass/fail taken again from
    its stored summary with this spec's collect and bounds."""
    summary = json.loads(old["summary_json"]) if old.get("summary_json") else None
    res = {"exit_code": old.get("exit_code"), "error": old.get("error"), "summary": summary,
           "status": old.get("status"), "wall_s": old.get("wall_s"), "worker": old.get("worker")}
    return make_row(ls, run, res)


def columns(ls: LoadedSpec) -> list[str]:
    params = list(ls.spec.grid) + list(ls.spec.draws.keys if ls.spec.draws else ())
    return [*FIXED_HEAD, *params, *(c.key for c in ls.spec.collected), *FIXED_TAIL, "summary_json"]


def _array(values):
    import pyarrow as pa

    try:
        arr = pa.array(values)
        if pa.types.is_null(arr.type):
            arr = pa.array(values, type=pa.float64())
        return arr
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
        return pa.array([None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in values],
                        type=pa.string())


def to_table(ls: LoadedSpec, rows: list[dict]):
    import pyarrow as pa

    cols = columns(ls)
    arrays = []
    for c in cols:
        vals = [r.get(c) for r in rows]
        if c in ("index", "draw", "exit_code"):
            arrays.append(pa.array(vals, type=pa.int64()))
        elif c == "pass":
            arrays.append(pa.array(vals, type=pa.bool_()))
        elif c in ("run_id", "error", "status", "worker", "summary_json"):
            arrays.append(pa.array(vals, type=pa.string()))
        elif c == "wall_s":
            arrays.append(pa.array(vals, type=pa.float64()))
        else:
            # a metric or parameter that is a number in some rows and null in others stays a number
            arrays.append(_array(vals))
    meta = {"epneu_sweep.spec": json.dumps(ls.spec.model_dump(mode="json")), "epneu_sweep.name": ls.name}
    return pa.Table.from_arrays(arrays, names=cols).replace_schema_metadata(meta)


def write(ls: LoadedSpec, rows: list[dict], out: str) -> list[str]:
    """Parquet and CSV (the CSV without the stored summaries), each written whole and moved
    into place: an interrupted write never leaves a half table for --resume."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    os.makedirs(out, exist_ok=True)
    table = to_table(ls, rows)
    paths = [os.path.join(out, TABLE), os.path.join(out, CSV)]
    tmp = paths[0] + ".tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, paths[0])
    tmp = paths[1] + ".tmp"
    pcsv.write_csv(table.drop_columns(["summary_json"]), tmp)
    os.replace(tmp, paths[1])
    return paths


def read(out: str) -> list[dict]:
    """The rows of an earlier sweep in ``out`` ([] if there is none)."""
    import pyarrow.parquet as pq

    path = os.path.join(out, TABLE)
    if not os.path.exists(path):
        return []
    return pq.read_table(path).to_pylist()


# --- the printed summary and the markdown table ----------------------------------------------
def _fmt(v, c=None) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            return str(v)
        if c is None:
            return f"{v:.6g}" if isinstance(v, float) else str(v)
        return format(v * c.scale, c.format)
    return str(v)


def _num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def markdown(ls: LoadedSpec, rows: list[dict], max_rows: int | None = None) -> str:
    spec = ls.spec
    params = list(spec.grid) + list(spec.draws.keys if spec.draws else ())
    show_exit = any(r.get("exit_code") != 0 for r in rows)
    head = [*params, *(c.title for c in spec.collected)]
    if spec.bounds:
        head.append("pass")
    if show_exit:
        head += ["exit", "error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows[:max_rows]:
        cells = [_fmt(r.get(p)) for p in params] + [_fmt(r.get(c.key), c) for c in spec.collected]
        if spec.bounds:
            cells.append("yes" if r.get("pass") else "NO")
        if show_exit:
            cells += [_fmt(r.get("exit_code")), (r.get("error") or "").replace("|", "/")[:120]]
        lines.append("| " + " | ".join(cells) + " |")
    if max_rows is not None and len(rows) > max_rows:
        lines.append(f"\n({len(rows) - max_rows} more rows in {TABLE})")
    return "\n".join(lines) + "\n"


def summary_text(ls: LoadedSpec, rows: list[dict], *, ran: int, resumed: int, engine: str, wall_s: float,
                 out: str, files: list[str], runs: list[Run] | None = None) -> str:
    """The printed summary; with bounds, the certificate (:mod:`.certificate`) after the exit
    codes (``runs``: the expanded runs, for the ``epneu-run`` line of each worst run)."""
    from . import certificate
    spec = ls.spec
    n = len(rows)
    npass = sum(1 for r in rows if r.get("pass"))
    codes = Counter("lost" if r.get("status") == "lost" else r.get("exit_code") for r in rows)
    metric = spec.report_metric
    c_metric = next((c for c in spec.collected if c.key == metric), None)
    params = list(spec.grid) + list(spec.draws.keys if spec.draws else ())
    lines = [f"epneu-sweep: {ls.name}: {n} runs ({ran} run now, {resumed} from an earlier sweep) on {engine} "
             f"in {wall_s:.1f} s",
             f"  pass: {npass}/{n} ({100.0 * npass / n if n else 0:.1f} %)"
             + (f"; bounds: {'; '.join(str(b) for b in spec.parsed_bounds)}" if spec.bounds else "; no bounds: "
                "pass = exit code 0"),
             "  exit codes: " + ", ".join(f"{k} x{v}" for k, v in sorted(codes.items(), key=lambda kv: str(kv[0])))]
    cert = certificate.text(ls, rows, None if runs is None else {r.run_id: r for r in runs}, _fmt)
    certified = bool(cert)
    lines += cert
    ranked = [r for r in rows if _num(r.get(metric))]
    worst_max = spec.worst_is_max
    ranked.sort(key=lambda r: r[metric], reverse=worst_max)

    def show(r):
        p = ", ".join(f"{k}={_fmt(r.get(k))}" for k in params)
        return f"    {r['run_id']}  {p}  {metric} = {_fmt(r[metric], c_metric)}" \
               + (f" ({c_metric.label})" if c_metric and c_metric.label else "") \
               + ("" if not spec.bounds else ("  pass" if r.get("pass") else "  FAIL"))

    k = spec.report.rows
    if ranked and not certified:   # with bounds, the certificate lists the worst, each with its line
        lines.append(f"  worst {min(k, len(ranked))} by {metric} ({'largest' if worst_max else 'smallest'} first):")
        lines += [show(r) for r in ranked[:k]]
    if ranked:
        lines.append(f"  best {min(k, len(ranked))} by {metric}:")
        lines += [show(r) for r in ranked[::-1][:k]]
    failed = [r for r in rows if r.get("exit_code") != 0]
    if failed:
        lines.append(f"  {len(failed)} run(s) did not complete with exit 0; first: {failed[0]['run_id']} "
                     f"exit {failed[0].get('exit_code')}: {failed[0].get('error')}")
    missing = [c.key for c in spec.collected
               if any(r.get("exit_code") == 0 for r in rows)
               and all(r.get(c.key) is None for r in rows if r.get("exit_code") == 0)]
    if missing:
        lines.append(f"  warning: not in any run's summary: {', '.join(missing)}")
    lines.append("  wrote: " + ", ".join(os.path.relpath(f) if not os.path.isabs(out) else f for f in files))
    return "\n".join(lines)


# --- figures ---------------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def heatmap_axes(ls: LoadedSpec) -> tuple[str, str, str | None] | None:
    spec = ls.spec
    keys = list(spec.grid)
    if spec.report.heatmap:
        x, y = spec.report.heatmap
    elif len(keys) == 2:
        x, y = keys
    elif len(keys) == 3 and spec.report.facet:
        x, y = [k for k in keys if k != spec.report.facet]
    else:
        return None
    facet = spec.report.facet
    if facet is None:
        rest = [k for k in keys if k not in (x, y)]
        facet = rest[0] if len(rest) == 1 else None
    return x, y, facet


def figures(ls: LoadedSpec, rows: list[dict], out: str) -> list[str]:
    paths = []
    axes = heatmap_axes(ls)
    if axes and rows:
        paths.append(heatmap(ls, rows, out, *axes))
    if ls.spec.draws and rows:
        p = montecarlo(ls, rows, out)
        if p:
            paths.append(p)
        from .certificate import figure as certificate_figure

        p = certificate_figure(ls, rows, out)
        if p:
            paths.append(p)
    return paths


def heatmap(ls: LoadedSpec, rows, out, xk, yk, facet) -> str:
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize

    from .spec import grid_values

    plt = _plt()
    spec = ls.spec
    metric = spec.report_metric
    c = next((c for c in spec.collected if c.key == metric), None)
    xs = [lab for lab, _ in grid_values(spec, xk)]
    ys = [lab for lab, _ in grid_values(spec, yk)]
    fs = [lab for lab, _ in grid_values(spec, facet)] if facet else [None]
    worst = max if spec.worst_is_max else min
    cells = {}
    for f in fs:
        m = np.full((len(ys), len(xs)), np.nan)
        ok = np.zeros((len(ys), len(xs)), dtype=bool)
        for i, yv in enumerate(ys):
            for j, xv in enumerate(xs):
                sel = [r for r in rows if r.get(xk) == xv and r.get(yk) == yv and (f is None or r.get(facet) == f)]
                vals = [r[metric] for r in sel if _num(r.get(metric)) and r.get("exit_code") == 0]
                if vals and len(vals) == len(sel):
                    m[i, j] = worst(vals)
                ok[i, j] = bool(sel) and all(r.get("pass") for r in sel)
        cells[f] = (m, ok)
    allv = np.concatenate([m[np.isfinite(m)] for m, _ in cells.values()]) if cells else np.array([])
    scale = c.scale if c else 1.0
    if allv.size and np.all(allv > 0) and allv.max() / allv.min() > 30:
        norm = LogNorm(vmin=allv.min() * scale, vmax=allv.max() * scale)
    elif allv.size:
        norm = Normalize(vmin=allv.min() * scale, vmax=allv.max() * scale)
    else:
        norm = Normalize(0, 1)
    nf = len(fs)
    fig, axs = plt.subplots(1, nf, figsize=(1.2 + 1.25 * len(xs) * nf + 1.0, 0.9 + 0.7 * len(ys)), squeeze=False)
    im = None
    for ax, f in zip(axs[0], fs):
        m, ok = cells[f]
        im = ax.imshow(m * scale, norm=norm, cmap="viridis_r" if spec.worst_is_max else "viridis", aspect="auto")
        for i in range(len(ys)):
            for j in range(len(xs)):
                txt = "fail" if not np.isfinite(m[i, j]) else format(m[i, j] * scale, c.format if c else ".3g")
                if spec.bounds and np.isfinite(m[i, j]) and not ok[i, j]:
                    txt += "\n(fail)"
                light = np.isfinite(m[i, j]) and (norm(m[i, j] * scale) < 0.5) == spec.worst_is_max
                ax.text(j, i, txt, ha="center", va="center", fontsize=8,
                        color="k" if light or not np.isfinite(m[i, j]) else "w")
        ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        ax.set_yticks(range(len(ys)), [str(y) for y in ys])
        ax.set_xlabel(xk)
        if ax is axs[0][0]:
            ax.set_ylabel(yk)
        if f is not None:
            ax.set_title(f"{facet} = {f}", fontsize=9)
    many = len(rows) > len(xs) * len(ys) * len(fs)
    label = (c.title if c else metric) + (f" (worst of {'larger' if spec.worst_is_max else 'smaller'})" if many else "")
    fig.colorbar(im, ax=axs[0].tolist(), label=label, shrink=0.9)
    fig.suptitle(f"{ls.name}: {metric}", fontsize=10, y=1.02 + (0.3 / fig.get_figheight() if facet else 0.0))
    path = os.path.join(out, f"heatmap_{metric}.png")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def montecarlo(ls: LoadedSpec, rows, out) -> str | None:
    import numpy as np

    plt = _plt()
    spec = ls.spec
    metrics = [c for c in spec.collected if any(_num(r.get(c.key)) for r in rows)][:4]
    if not metrics:
        return None
    fig, axs = plt.subplots(len(metrics), 2, figsize=(10, 2.6 * len(metrics)), squeeze=False)
    for (ah, ac), c in zip(axs, metrics):
        v = np.array([r[c.key] for r in rows if _num(r.get(c.key))], dtype=float) * c.scale
        nfail = sum(1 for r in rows if not _num(r.get(c.key)))
        ah.hist(v, bins=min(40, max(5, int(np.sqrt(v.size)) + 1)), color="tab:blue", alpha=0.8)
        ah.set_xlabel(c.title)
        ah.set_ylabel("runs")
        xs = np.sort(v)
        ac.step(xs, np.arange(1, xs.size + 1) / xs.size, where="post")
        ac.set_xlabel(c.title)
        ac.set_ylabel("fraction of runs ≤ x")
        ac.set_ylim(0, 1.02)
        lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
        reach = max(hi - lo, 0.25 * max(abs(lo), abs(hi)), 1e-300)
        off_scale = []
        for b in spec.parsed_bounds:
            if b.key != c.key:
                continue
            for x in [b.value] + ([b.lower[1]] if b.lower else []):
                x *= c.scale
                if lo - 2 * reach <= x <= hi + 2 * reach:   # a limit far off the data squeezes it flat
                    for a in (ah, ac):
                        a.axvline(x, color="tab:red", ls="--", lw=1, label=str(b))
                    ac.legend(fontsize=8, loc="lower right")
                else:
                    off_scale.append(str(b))
        title = f"{c.key}: {v.size} runs" + (f" ({nfail} without a value)" if nfail else "") \
            + (f"; bound off scale: {', '.join(off_scale)}" if off_scale else "")
        ah.set_title(title, fontsize=9)
    fig.suptitle(f"{ls.name}: {len(rows)} runs", fontsize=10)
    fig.tight_layout()
    path = os.path.join(out, "montecarlo.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
