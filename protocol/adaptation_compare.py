"""The static decoder against the adaptive ones, closed loop: ``errloop replicate
--adaptations none,supervised,unsupervised,both``.

Each adaptation (``[decoding] adaptation``) is a replication of its own (``DIR/<mode>/``,
same subjects, conditions and seeds, so run ``k`` of a subject meets the same training
errors and EEG in every mode until the decoders differ). The comparison pairs every run
with the static run of the same subject, condition and seed and averages per subject: online
testing AUC, C, E, complete route iterations, steps per target-learning iteration and the
correct-guess share, each adaptive mode beside the static one with the paired difference of
the AUC. Once the decoders differ, the sessions differ (other decisions, other routes, other
moves), so that difference carries the closed loop's run-to-run spread; ``d_auc_moves``
pairs exactly: each adaptive run's online AUC against its own frozen training decoder
replayed on the same testing windows (``static_auc``). The goal of the adaptive decoder
(issue: a mean lift of the online AUC of at least ``GOAL_LIFT`` in each condition with no
subject worse by more than ``GOAL_WORST``) is checked per condition and mode.
"""

from __future__ import annotations

import csv
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.adaptation import ADAPTATIONS
from errloop.core.runtime.config import ConfigError
from errloop.protocol.replicate import RunSpec, replicate
from errloop.protocol.report import _write_text
from errloop.protocol.report_tables import write_csv

__all__ = ["COMPARED", "GOAL_LIFT", "GOAL_WORST", "compare_adaptations", "markdown",
           "read_tables", "replicate_adaptations", "summarise", "write_comparison"]

#: Per-run numbers compared (tables.csv columns).
COMPARED = ("test_auc", "test_c", "test_e", "route_iterations", "target_steps",
            "correct_guess")
#: The frozen training decoder replayed on the run's own testing windows (tables.csv).
FROZEN = "static_auc"
GOAL_LIFT = 0.05
GOAL_WORST = -0.02
STATIC = "none"


def read_tables(path: Path) -> list[dict[str, Any]]:
    """A replication's ``tables.csv`` rows with the numbers as floats (empty = NaN)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no runs")
    return [{k: (_number(v) if k in (*COMPARED, FROZEN, "base_seed") else v)
             for k, v in r.items()} for r in rows]


def _number(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def _mean(values: Sequence[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return float(np.mean(kept)) if kept else math.nan


def compare_adaptations(tables: Mapping[str, Sequence[dict[str, Any]]]
                        ) -> list[dict[str, Any]]:
    """One row per subject, condition and mode: the mean over its seeds of each compared
    number, and ``d_auc``, the mean paired AUC difference to the static runs of the same
    seeds (NaN for the static mode itself)."""
    if STATIC not in tables:
        raise ValueError("the comparison needs the static decoder's runs (adaptation 'none')")
    static = {(r["subject"], r["condition"], r["base_seed"]): r for r in tables[STATIC]
              if r["status"] == "complete"}
    out = []
    for mode, rows in tables.items():
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in rows:
            if r["status"] == "complete":
                groups.setdefault((r["subject"], r["condition"]), []).append(r)
        for (subject, condition), group in sorted(groups.items()):
            pairs = [(r, static[(subject, condition, r["base_seed"])]) for r in group
                     if (subject, condition, r["base_seed"]) in static]
            row: dict[str, Any] = {"subject": subject, "condition": condition, "mode": mode,
                                   "seeds": len(group)}
            row.update({k: _mean([r[k] for r in group]) for k in COMPARED})
            row["d_auc"] = (_mean([r["test_auc"] - s["test_auc"] for r, s in pairs])
                            if mode != STATIC else math.nan)
            row["d_auc_moves"] = (_mean([r["test_auc"] - r.get(FROZEN, math.nan)
                                         for r in group]) if mode != STATIC else math.nan)
            out.append(row)
    return out


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per condition and mode: the means over subjects, the mean and the worst subject's
    AUC difference, and whether the goal is met."""
    out = []
    keys = sorted({(r["condition"], r["mode"]) for r in rows},
                  key=lambda k: (k[0], k[1] != STATIC, k[1]))
    for condition, mode in keys:
        group = [r for r in rows if r["condition"] == condition and r["mode"] == mode]
        row: dict[str, Any] = {"condition": condition, "mode": mode, "subjects": len(group),
                               "runs": sum(r["seeds"] for r in group)}
        row.update({k: _mean([r[k] for r in group]) for k in COMPARED})
        deltas = [r["d_auc"] for r in group if not math.isnan(r["d_auc"])]
        row["d_auc"] = _mean(deltas)
        row["worst_d_auc"] = min(deltas) if deltas else math.nan
        same = [r["d_auc_moves"] for r in group if not math.isnan(r["d_auc_moves"])]
        row["d_auc_moves"] = _mean(same)
        row["worst_d_auc_moves"] = min(same) if same else math.nan
        row["goal_met"] = ("" if mode == STATIC else
                           "yes" if deltas and row["d_auc"] >= GOAL_LIFT
                           and row["worst_d_auc"] >= GOAL_WORST else "no")
        out.append(row)
    return out


_HEADERS = {"test_auc": "AUC", "test_c": "C", "test_e": "E", "route_iterations": "route it.",
            "target_steps": "target steps", "correct_guess": "correct guess",
            "d_auc": "ΔAUC", "worst_d_auc": "worst ΔAUC", "goal_met": "goal",
            "d_auc_moves": "ΔAUC same moves", "worst_d_auc_moves": "worst same moves"}


def _fmt(v: Any, key: str) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        if key.startswith(("d_auc", "worst_d_auc")):
            return f"{v:+.3f}"
        return f"{v:.1f}" if key in ("route_iterations", "target_steps") else f"{v:.3f}"
    return str(v)


def markdown(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """Rows as a Markdown table (the README's form)."""
    head = [_HEADERS.get(c, c) for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r[c], c) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_comparison(tables: Mapping[str, Sequence[dict[str, Any]]], out_dir: Path,
                     note: str = "") -> tuple[list[dict[str, Any]], Path]:
    """``adaptation.csv`` (per subject), ``adaptation_summary.csv`` (per condition),
    ``adaptation.md`` and ``adaptation.html`` in ``out_dir``; returns the summary rows and
    the page."""
    rows = compare_adaptations(tables)
    summary = summarise(rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out_dir / "adaptation.csv")
    write_csv(summary, out_dir / "adaptation_summary.csv")
    per_condition = ("condition", "mode", "subjects", "runs", *COMPARED, "d_auc",
                     "worst_d_auc", "goal_met", "d_auc_moves", "worst_d_auc_moves")
    per_subject = ("subject", "condition", "mode", "seeds", *COMPARED, "d_auc", "d_auc_moves")
    goal = (f"Goal: mean ΔAUC ≥ {GOAL_LIFT} in each condition, no subject below "
            f"{GOAL_WORST:+}. ΔAUC: paired with the static run of the same seed (whose "
            "session went its own way once the decoders differed). ΔAUC same moves: the "
            "adaptive run's online AUC against its frozen training decoder replayed on the "
            "same testing windows (static_auc), the exact pairing.")
    text = (f"# Static vs adaptive decoder, closed loop\n\n{note}\n\n{goal}\n\n"
            + markdown(summary, per_condition) + "\n## Per subject\n\n"
            + markdown(rows, per_subject))
    _write_text(out_dir / "adaptation.md", text)
    links = "".join(f"<li><a href='{html.escape(m)}/report/index.html'>{html.escape(m)}</a>"
                    "</li>" for m in tables)

    def table(rs: Sequence[dict[str, Any]], cols: Sequence[str]) -> str:
        head = "".join(f"<th>{html.escape(_HEADERS.get(c, c))}</th>" for c in cols)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(r[c], c))}</td>" for c in cols)
                       + "</tr>" for r in rs)
        return f"<table><tr>{head}</tr>{body}</table>"

    page = ("<!doctype html><html><head><meta charset='utf-8'><title>adaptive decoder</title>"
            "<style>body{font-family:sans-serif;margin:2em}td,th{border:1px solid #ccc;"
            "padding:3px 8px;text-align:right}table{border-collapse:collapse}</style></head>"
            f"<body><h1>Static vs adaptive decoder, closed loop</h1><p>{html.escape(note)}</p>"
            f"<p>{html.escape(goal)}</p>{table(summary, per_condition)}<h2>Per subject</h2>"
            f"{table(rows, per_subject)}<p>data: <a href='adaptation.csv'>adaptation.csv</a>, "
            "<a href='adaptation_summary.csv'>adaptation_summary.csv</a>; each mode's report: "
            f"<ul>{links}</ul></p></body></html>")
    _write_text(out_dir / "adaptation.html", page)
    return summary, out_dir / "adaptation.html"


def replicate_adaptations(runs: Sequence[RunSpec], out_dir: Path, modes: Sequence[str],
                          settings: Sequence[str] = (), note: str = "", **options: Any
                          ) -> tuple[list[dict[str, Any]], Path]:
    """:func:`~errloop.protocol.replicate.replicate` once per adaptation mode into
    ``out_dir/<mode>`` (finished runs kept, as there), then :func:`write_comparison`;
    ``options`` go to ``replicate`` (sim, n_jobs, scheduler, progress, ...)."""
    unknown = [m for m in modes if m not in ADAPTATIONS]
    if unknown or STATIC not in modes:
        raise ConfigError([f"--adaptations: expected {STATIC} and any of "
                           f"{', '.join(ADAPTATIONS[1:])}, got {','.join(modes)}"])
    if any(s.partition("=")[0].strip() == "decoding.adaptation" for s in settings):
        raise ConfigError(["--set: decoding.adaptation is set per mode by --adaptations"])
    tables = {}
    for mode in dict.fromkeys(modes):
        rows, _ = replicate(runs, Path(out_dir) / mode,
                            [*settings, f"decoding.adaptation={mode}"], **options)
        tables[mode] = rows
    return write_comparison(tables, Path(out_dir), note)
