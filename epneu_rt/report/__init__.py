"""``epneu-report RUN.mcap [--out DIR]``: figures and a summary of a recorded run.

Streams the log with :func:`epneu_rt.record.open_cycles` (one pass, batch by batch, bounded
memory on any log length; binary and former JSON logs; a truncated log from a killed writer
is fine; a rotated set is read from its first file) and writes into ``DIR`` (default:
``<log folder>/<stem>_report/``):

* ``position.png`` — position y (m) and reference y_ref vs time (s) (the paper's Fig. 3);
  the simulated true position y_true is drawn too when the log has it (NaN on hardware),
  and stands in for y when y is missing;
* ``control_pressure.png`` — u_P (V) vs t on top, p_N (bar, absolute) below (Fig. 4);
* ``sigma_log.png`` — |sigma| (m) on a log scale, with a vertical line at tF
  (``metadata["design"]["tf"]``, else ``metadata["config"]["controller"]["tf"]``);
* ``perturbation.png`` — the perturbation actuator's force reference F_ext,ref and the force
  it obtained F_ext (N) vs t (the paper's Fig. 2), when the log has them (``load.enabled``:
  the reference; the load's measurement, or the simulated true force);
* ``summary.json`` — the printed summary as JSON.

The summary's figures are those of :mod:`epneu_rt.runtime.metrics` (as in ``epneu-run``'s own
summary), accumulated batch by batch (:class:`Analysis`; the same numbers as
``metrics.tracking``/``metrics.control`` on the whole arrays, up to the summation order): the
tracking error is ``y_true - y_ref`` where ``y_true`` is known (simulation), else
``y - y_ref``; ``|sigma(tF)|`` is the sample nearest tF, the sup/rms are over ``t >= tF``.
The figures plot every sample of a log of up to :data:`MAX_PLOT_POINTS` cycles; a longer one
is decimated as it streams by (:class:`Envelope`: each bucket's minimum and maximum, at their
own times, so peaks survive).

Exit status: 0 on success; 2, with one line on stderr, when the file is missing or unreadable.

One job per module (issue 28 item 4): :mod:`.analysis` computes (the summary, the envelopes),
:mod:`.figures` draws (matplotlib, the ``[report]`` extra), this module is the command line
and the printed summary.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from ..errors import MissingExtra, require_extra
from .analysis import MAX_PLOT_POINTS, Analysis, Envelope, analyse_log, summarize, tracking_error
from .figures import make_figures

__all__ = ["main", "print_summary", "Analysis", "Envelope", "analyse_log", "summarize", "tracking_error",
           "make_figures", "MAX_PLOT_POINTS", "EXIT_OK", "EXIT_UNREADABLE"]

EXIT_OK = 0
EXIT_UNREADABLE = 2


def _fmt(x, scale=1.0, spec=".4g"):
    return "n/a" if x is None else format(x * scale, spec)


def print_summary(s: dict, path: str, out_dir: str, stream=None) -> None:
    lines = [
        f"epneu-report: {path}",
        f"  {s['cycles']} cycles, duration {_fmt(s['duration_s'], spec='.3f')} s"
        f" (t {_fmt(s['t_start'], spec='.3f')} .. {_fmt(s['t_end'], spec='.3f')} s),"
        f" truncated: {'yes' if s['truncated'] else 'no'}",
        ("  stop: " + ("the last row is the final safe write at t = {t:.3f} s: u_P = {u_P:g} V, u_N = {u_N:g} V"
                       .format(**s["safe_stop"]) if s.get("safe_stop") and None not in s["safe_stop"].values()
                       else "no final safe write in the log (the run or its log did not end cleanly)")),
        f"  control: max |u| = {_fmt(s['max_abs_u'])} V, total variation of u = {_fmt(s['total_variation_u'])} V,"
        f" saturated {_fmt(s['saturated_fraction'], 100, '.3g')} %",
    ]
    if s["tf"] is not None:
        lines.append(f"  tracking: tF = {s['tf']:g} s ({s['tf_source']}), |sigma(tF)| = "
                     f"{_fmt(s['sigma_at_tf'], 1e3)} mm, sup |sigma| after tF = "
                     f"{_fmt(s['max_abs_sigma_after_tf'], 1e3)} mm, rms after tF = "
                     f"{_fmt(s['rms_sigma_after_tf'], 1e3)} mm  [error = {s['tracking_error_source']}]")
    else:
        lines.append("  tracking: tF unknown (no design/config metadata)")
    if s.get("load"):
        lines.append(f"  load: rms(F_ext - F_ext,ref) = {_fmt(s['load']['rms_error'])} N, max |F_ext - F_ext,ref| = "
                     f"{_fmt(s['load']['max_abs_error'])} N over {s['load']['cycles']} cycles")
    if s["faults"]:
        kinds = ", ".join(f"{f['kind']}@{_fmt(f['t'], spec='.3f')}s" for f in s["faults"][:10])
        more = f" (+{len(s['faults']) - 10} more)" if len(s["faults"]) > 10 else ""
        lines.append(f"  faults: {len(s['faults'])}: {kinds}{more}")
    else:
        lines.append("  faults: none")
    if s.get("flag_counts"):
        nz = {k: v for k, v in s["flag_counts"].items() if v}
        if nz:
            lines.append("  flagged cycles: " + ", ".join(f"{k} {v}" for k, v in nz.items()))
    lines.append(f"  figures and summary.json in {out_dir}")
    print("\n".join(lines), file=stream or sys.stdout)


def _default_out(path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    stem = os.path.splitext(os.path.basename(path))[0]
    return os.path.join(folder, f"{stem}_report")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="epneu-report", description="Figures and summary of an epneu-rt MCAP log.")
    ap.add_argument("log", help="RUN.mcap (the first file of a rotated set)")
    ap.add_argument("--out", help="output folder (default: <stem>_report/ next to the log)")
    args = ap.parse_args(argv)
    try:   # the figures are the report's job: matplotlib is pyproject's [report] extra
        require_extra("report", "epneu-report", "matplotlib")
    except MissingExtra as exc:
        print(f"epneu-report: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    from ..record import open_cycles

    path = args.log
    try:
        stream = open_cycles(path)
        a = Analysis(stream.names, stream.metadata)
        for batch in stream.batches(a.columns):
            a.add(batch)
    except FileNotFoundError:
        print(f"epneu-report: {path}: no such file", file=sys.stderr)
        return EXIT_UNREADABLE
    except (OSError, ValueError, KeyError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"epneu-report: cannot read {path}: {msg}", file=sys.stderr)
        return EXIT_UNREADABLE
    out_dir = args.out or _default_out(path)
    s = a.summary(stream.files, stream.truncated, stream.faults)
    make_figures(a, out_dir, s["tf"])
    with open(os.path.join(out_dir, "summary.json"), "w", encoding="utf-8") as fh:
        json.dump({"log": os.path.abspath(path), **s}, fh, indent=2, default=str)
        fh.write("\n")
    try:
        print_summary(s, path, out_dir)
        sys.stdout.flush()
    except BrokenPipeError:   # `epneu-report RUN.mcap | head`: the reader left, the files are written
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
