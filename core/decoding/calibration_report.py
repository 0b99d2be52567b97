"""The calibration report folder: what a researcher looks at after calibrating.

``write_calibration_report(result, epochs, labels, out_dir)`` writes

* ``report.json`` — every CV score of every decoder at every delay, the selected decoder,
  data summary and settings (machine-readable);
* ``summary.md`` — the subject's Table I/II row (delay, C, E, AUC) per decoder, selected first;
* ``auc_per_delay.png`` — AUC against delay for each decoder, best delay marked;
* ``grand_average.png`` — correct, error and error − correct averages at FCz with the
  selected window shaded.

Every file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.recording.session_recording import write_json_atomic

__all__ = ["table_row", "write_calibration_report"]


def table_row(
    result: CalibrationResult, subject: str, decoder: str | None = None
) -> dict[str, Any]:
    """The Table I/II row: subject, decoder, delay, C, E, AUC (at that decoder's best delay)."""
    scores = result.scores[decoder or result.selected]
    i = scores.best_index
    return {
        "subject": subject,
        "decoder": scores.decoder,
        "delay": scores.best_delay,
        "C": float(scores.c[i]),
        "E": float(scores.e[i]),
        "AUC": float(scores.auc[i]),
    }


def _summary_markdown(result: CalibrationResult, subject: str) -> str:
    names = [result.selected] + [n for n in result.scores if n != result.selected]
    lines = [
        f"# ErrP calibration — {subject}",
        "",
        (
            f"{result.n_trials} trials ({result.n_errors} errors), {result.folds}-fold CV, "
            f"seed {result.seed}; selected decoder: **{result.selected}** at "
            f"{result.best_delay:.2f} s."
        ),
        "",
        "| subject | decoder | delay s | C | E | AUC |",
        "|---|---|---|---|---|---|",
    ]
    for name in names:
        r = table_row(result, subject, name)
        lines.append(
            f"| {subject} | {name} | {r['delay']:.2f} | {r['C']:.2f} | {r['E']:.2f} | "
            f"{r['AUC']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _save_figure_atomic(fig: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)


def _plot_auc(result: CalibrationResult, subject: str, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.6))
    ax = fig.add_subplot()
    for name, s in result.scores.items():
        style = "-o" if name == result.selected else "--s"
        ax.errorbar(s.delays, s.auc, yerr=s.auc_std, fmt=style, capsize=2, label=name)
        ax.plot([s.best_delay], [s.best_auc], "k*", markersize=10)
    ax.axhline(0.5, color="grey", linewidth=0.8, linestyle=":")
    ax.set_xlabel("window delay after onset (s)")
    ax.set_ylabel(f"{result.folds}-fold CV ROC AUC")
    ax.set_title(f"{subject}: AUC per delay (selected: {result.selected})")
    ax.legend()
    _save_figure_atomic(fig, path)


def _plot_grand_average(
    result: CalibrationResult,
    epochs: np.ndarray,
    labels: np.ndarray,
    channel: str,
    subject: str,
    path: Path,
) -> None:
    from matplotlib.figure import Figure

    names = [c.upper() for c in result.model.channel_names]
    ch = names.index(channel.upper()) if channel.upper() in names else 0
    fs = result.model.sampling_rate
    t = np.arange(epochs.shape[2]) / fs
    correct = epochs[labels == 0, ch].mean(axis=0)
    error = epochs[labels == 1, ch].mean(axis=0)
    fig = Figure(figsize=(6.5, 3.6))
    ax = fig.add_subplot()
    ax.plot(t, correct, label=f"correct (n={int((labels == 0).sum())})")
    ax.plot(t, error, label=f"error (n={int((labels == 1).sum())})")
    ax.plot(t, error - correct, "k", linewidth=2, label="error − correct")
    d = result.best_delay
    ax.axvspan(d, d + result.model.window_s, color="tab:green", alpha=0.15,
               label=f"window {d:.1f}–{d + result.model.window_s:.1f} s")
    ax.axhline(0, color="grey", linewidth=0.8)
    ax.set_xlabel("time after onset (s)")
    ax.set_ylabel("amplitude (µV)")
    ax.set_title(f"{subject}: grand averages at {result.model.channel_names[ch]}")
    ax.legend(fontsize=8)
    _save_figure_atomic(fig, path)


def write_calibration_report(
    result: CalibrationResult,
    epochs: np.ndarray,
    labels: np.ndarray,
    out_dir: str | os.PathLike[str],
    subject: str = "subject",
    channel: str = "FCz",
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the report folder for ``result`` computed from ``epochs``/``labels``; returns it.

    ``channel`` is the electrode of the grand-average plot (the first channel if absent);
    ``extra`` is added to ``report.json`` under ``"source"`` (e.g. the input file).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = np.asarray(labels).astype(int)
    report = result.to_dict()
    report["subject"] = subject
    report["table_row"] = table_row(result, subject)
    report["channel_names"] = list(result.model.channel_names)
    if extra:
        report["source"] = extra
    write_json_atomic(out / "report.json", report)
    _write_text_atomic(out / "summary.md", _summary_markdown(result, subject))
    _plot_auc(result, subject, out / "auc_per_delay.png")
    _plot_grand_average(result, np.asarray(epochs), labels, channel, subject,
                        out / "grand_average.png")
    return out

