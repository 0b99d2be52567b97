"""Tables I/II of a report: every session next to its subject's published row, with the
difference, per condition and with the condition's mean; also written as CSV."""

from __future__ import annotations

import csv
import html
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.paper_results import published
from errloop.protocol.report import ROW_COLUMNS, SessionFigures, _write_text, session_row

__all__ = ["PAPER_COLUMNS", "comparison_rows", "html_tables", "paper_values", "write_csv"]

#: The published columns of Tables I/II (the fields of
#: :class:`~errloop.core.decoding.paper_results.Published` without their ``_s``).
PAPER_COLUMNS = ("delay", "train_c", "train_e", "train_auc", "test_c", "test_e", "test_auc")


def paper_values(subject: str) -> tuple[str, dict[str, float]] | None:
    """The paper's condition and row for ``subject`` (None for a subject not in the paper)."""
    pub = published(subject)
    if pub is None:
        return None
    return pub.condition, {"delay": pub.delay_s, **{c: getattr(pub, c) for c in PAPER_COLUMNS[1:]}}


def comparison_rows(sessions: Sequence[SessionFigures]) -> list[dict[str, Any]]:
    """One row per session (ours, paper, difference), then one mean row per condition."""
    rows = []
    for s in sessions:
        ours = session_row(s)
        paper = paper_values(s.subject)
        row: dict[str, Any] = {"session": s.name, "subject": s.subject,
                               "condition": s.condition,
                               "status": "complete" if s.complete else "incomplete"}
        for col in ROW_COLUMNS:
            row[col] = ours[col]
            if col in PAPER_COLUMNS:
                row[f"paper_{col}"] = paper[1][col] if paper else math.nan
                row[f"diff_{col}"] = row[col] - row[f"paper_{col}"]
        rows.append(row)
    for cond in sorted({s.condition for s in sessions}):
        group = [r for r in rows if r["condition"] == cond]
        mean: dict[str, Any] = {
            "session": f"mean {cond}", "subject": f"{len(group)} session(s)", "condition": cond,
            "status": ("complete" if all(r["status"] == "complete" for r in group)
                       else "incomplete")}
        for key in group[0]:
            if key not in mean:
                values = [r[key] for r in group if not _missing(r[key])]
                mean[key] = float(np.mean(values)) if values else math.nan
        rows.append(mean)
    return rows


def _missing(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Rows as CSV (NaN written as an empty cell), atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: "" if _missing(v) else (round(v, 4) if isinstance(v, float) else v)
                         for k, v in r.items()})
    _write_text(path, buf.getvalue())


def _cell(v: Any, signed: bool = False) -> str:
    if _missing(v):
        return ""
    if isinstance(v, float):
        return f"{v:+.2f}" if signed else f"{v:.2f}"
    return html.escape(str(v))


_LABELS = {"delay": "delay s", "train_c": "train C", "train_e": "train E",
           "train_auc": "train AUC", "test_c": "test C", "test_e": "test E",
           "test_auc": "test AUC"}


def html_tables(sessions: Sequence[SessionFigures], out_dir: Path) -> str:
    """Tables I (V) and II (VT) as HTML; writes ``out_dir/tables_I_II.csv``."""
    rows = comparison_rows(sessions)
    write_csv(rows, out_dir / "tables_I_II.csv")
    head1 = ("<tr><th rowspan=2>session</th><th rowspan=2>subject</th>"
             + "".join(f"<th colspan=3>{_LABELS[c]}</th>" for c in PAPER_COLUMNS)
             + "<th rowspan=2>windows lost</th><th rowspan=2>route iters</th>"
             "<th rowspan=2>target iters</th><th rowspan=2>correct guess</th>"
             "<th rowspan=2>status</th></tr>")
    head2 = "<tr>" + "<th>ours</th><th>paper</th><th>Δ</th>" * len(PAPER_COLUMNS) + "</tr>"
    out = []
    for number, cond in (("I", "V"), ("II", "VT")):
        group = [r for r in rows if r["condition"] == cond]
        if not group:
            continue
        body = []
        for r in group:
            cells = [_cell(r["session"]), _cell(r["subject"])]
            for c in PAPER_COLUMNS:
                cells += [_cell(r[c]), _cell(r[f"paper_{c}"]), _cell(r[f"diff_{c}"], True)]
            cells += [_cell(r["test_lost"]), _cell(r["route_iterations"]),
                      _cell(r["target_iterations"]), _cell(r["correct_guess"]), _cell(r["status"])]
            style = " class='warn'" if r["status"] == "incomplete" else ""
            body.append(f"<tr{style}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        incomplete = (" (incomplete)" if any(r["status"] == "incomplete" for r in group)
                      else "")
        out.append(f"<h2>Table {number}: condition {cond}{incomplete}</h2><table>{head1}"
                   f"{head2}{''.join(body)}</table>")
    others = sorted({r["condition"] for r in rows} - {"V", "VT"})
    if others:
        out.append(f"<p>sessions of other conditions ({', '.join(others)}) are in "
                   "tables_I_II.csv</p>")
    per_delay = ""
    if len(sessions) == 1 and sessions[0].calibration.get("table"):
        cal = "".join(f"<tr><td>{r['delay']:.1f}</td><td>{r['auc']:.2f}</td>"
                      f"<td>{r['c']:.2f}</td><td>{r['e']:.2f}</td></tr>"
                      for r in sessions[0].calibration["table"])
        per_delay = ("<h2>Calibration per delay</h2><table><tr><th>delay s</th><th>AUC</th>"
                     f"<th>C</th><th>E</th></tr>{cal}</table>")
    return "".join(out) + per_delay + "<p class='data'>data: <a href='tables_I_II.csv'>" \
        "tables_I_II.csv</a></p>"
