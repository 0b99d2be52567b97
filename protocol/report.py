"""Session reports from recordings: an HTML page with PNG figures in the paper's layout.

Per session: grand averages E, C and E-C at FCz (Fig. 5a-c), the time-frequency of E-C
(Fig. 5d-f), the calibration row (Tables I/II), decoder performance during testing (C, E,
AUC against the task's true labels), route learning curves (Fig. 6) and target learning
steps (Fig. 7). Several run folders: one row per session and means per condition.
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402
from sklearn.metrics import roc_auc_score  # noqa: E402

from errloop.core.recording import RECORDING_NAME, Recording, load_recording  # noqa: E402

__all__ = ["SessionFigures", "analyse", "write_report"]

EPOCH_S = (-0.2, 1.5)


@dataclass
class SessionFigures:
    name: str
    condition: str
    times: np.ndarray
    error: np.ndarray  # grand average at FCz, error trials
    correct: np.ndarray
    tf_freqs: np.ndarray
    tf_times: np.ndarray
    tf_diff: np.ndarray  # relative power change E vs C
    calibration: dict[str, Any]
    testing: dict[str, float]
    route_steps: list[int]
    target_steps: list[int]
    target_correct: float | None


def _epochs(rec: Recording, onsets: np.ndarray, channel: int) -> tuple[np.ndarray, np.ndarray]:
    rate = rec.sampling_rate
    sos = signal.butter(4, (1, 10), btype="bandpass", fs=rate, output="sos")
    x = rec.eeg - rec.eeg.mean(axis=1, keepdims=True)
    filtered = signal.sosfiltfilt(sos, x[:, channel])  # zero-phase: offline analysis
    raw = x[:, channel]
    n0, n1 = int(EPOCH_S[0] * rate), int(EPOCH_S[1] * rate)
    idx = np.searchsorted(rec.eeg_t, onsets)
    ok = (idx + n0 >= 0) & (idx + n1 <= len(filtered))
    f = np.stack([filtered[i + n0 : i + n1] for i in idx[ok]])
    r = np.stack([raw[i + n0 : i + n1] for i in idx[ok]])
    return f, r, ok


def analyse(run_dir: Path) -> SessionFigures:
    rec = load_recording(run_dir / RECORDING_NAME)
    names = [c.upper() for c in rec.channel_names]
    ch = names.index("FCZ") if "FCZ" in names else 0
    moves = [e for e in rec.events if e["type"] == "MoveCommanded"]
    # a session that tested with a model calibrated before has no training moves
    train = ([m for m in moves if m["phase"] == "training"]
             or [m for m in moves if m["phase"] == "testing"])
    onsets = np.array([m["t"] for m in train])
    labels = np.array([m["is_error"] for m in train], dtype=bool)
    f, raw, ok = _epochs(rec, onsets, ch)
    labels = labels[ok]
    rate = rec.sampling_rate
    times = np.arange(f.shape[1]) / rate + EPOCH_S[0]
    freqs, tf_t, spec = signal.stft(raw, fs=rate, nperseg=64, noverlap=56, axis=-1)
    power = np.abs(spec) ** 2
    pe, pc = power[labels].mean(0), power[~labels].mean(0)
    tf_diff = (pe - pc) / (pc + 1e-12)
    calibration_path = run_dir / "calibration.json"
    calibration = json.loads(calibration_path.read_text()) if calibration_path.exists() else {}
    truth = {m["trial"]: m["is_error"] for m in moves if m["phase"] == "testing"}
    dec = [(truth[int(d["trial"])], d["is_error"] > 0.5, d["score"]) for d in rec.decisions
           if int(d["trial"]) in truth]
    testing: dict[str, float] = {}
    if dec:
        y = np.array([d[0] for d in dec])
        p = np.array([d[1] for d in dec])
        sc = np.array([d[2] for d in dec])
        testing = {"c": float(np.mean(~p[~y])) if (~y).any() else float("nan"),
                   "e": float(np.mean(p[y])) if y.any() else float("nan"),
                   "auc": float(roc_auc_score(y, sc)) if 0 < y.sum() < len(y) else float("nan"),
                   "n": float(len(y))}
    iterations = [e for e in rec.events if e["type"] == "IterationEnded"]
    route = [e["steps"] for e in iterations if e["phase"] == "route_learning"]
    target = [e["steps"] for e in iterations if e["phase"] == "target_learning"]
    guessed = [s["testing"]["last_step"] for s in rec.snapshots if s.get("testing")
               and s["testing"]["last_step"] and s["testing"]["last_step"]["mode"] == "target"]
    target_correct = (float(np.mean([g["guess_correct"] for g in guessed])) if guessed
                      else None)
    return SessionFigures(
        name=run_dir.name, condition=rec.header.get("condition", "?"), times=times,
        error=f[labels].mean(0), correct=f[~labels].mean(0), tf_freqs=freqs, tf_times=tf_t
        + EPOCH_S[0], tf_diff=tf_diff, calibration=calibration, testing=testing,
        route_steps=route, target_steps=target, target_correct=target_correct)


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


def _figures(sessions: Sequence[SessionFigures], out: Path) -> list[tuple[str, str]]:
    figs = []
    conditions = sorted({s.condition for s in sessions})
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), sharey=True)
    for cond in conditions:
        group = [s for s in sessions if s.condition == cond]
        e = np.mean([s.error for s in group], 0)
        c = np.mean([s.correct for s in group], 0)
        t = group[0].times
        for ax, y, title in zip(axes, (e, c, e - c), ("error (E)", "correct (C)", "E - C"),
                                strict=True):
            ax.plot(t, y, label=cond)
            ax.set_title(f"{title} at FCz")
            ax.axvline(0, color="k", lw=0.5)
            ax.set_xlabel("time after command (s)")
    axes[0].set_ylabel("µV")
    axes[2].legend()
    figs.append(("Grand averages at FCz (Fig. 5a-c)", _save(fig, out / "grand_average.png")))

    fig, axes = plt.subplots(1, len(conditions), figsize=(5.5 * len(conditions), 3.4),
                             squeeze=False)
    for ax, cond in zip(axes[0], conditions, strict=True):
        group = [s for s in sessions if s.condition == cond]
        d = np.mean([s.tf_diff for s in group], 0)
        keep = group[0].tf_freqs <= 20
        m = ax.pcolormesh(group[0].tf_times, group[0].tf_freqs[keep], 100 * d[keep],
                          cmap="RdBu_r", vmin=-50, vmax=50, shading="auto")
        ax.set_title(f"{cond}: power E vs C (%)")
        ax.set_xlabel("time after command (s)")
        ax.set_ylabel("Hz")
        fig.colorbar(m, ax=ax)
    figs.append(("Time-frequency of E - C at FCz (Fig. 5d-f)", _save(fig, out / "tf.png")))

    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    for s in sessions:
        if s.route_steps:
            ax.plot(np.arange(1, len(s.route_steps) + 1), s.route_steps, marker=".",
                    label=f"{s.name} ({s.condition})")
    ax.axhline(3, color="k", lw=0.5, ls="--")
    ax.set_xlabel("iteration")
    ax.set_ylabel("steps to target")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    figs.append(("Route learning (Fig. 6)", _save(fig, out / "route_learning.png")))

    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    data = [s.target_steps for s in sessions]
    if any(data):
        ax.boxplot([d or [np.nan] for d in data], tick_labels=[s.name for s in sessions])
    ax.set_ylabel("steps to target")
    ax.set_title("target learning")
    ax.tick_params(axis="x", rotation=20, labelsize=7)
    figs.append(("Target learning (Fig. 7)", _save(fig, out / "target_learning.png")))
    return figs


def _fmt(v: Any) -> str:
    return f"{v:.2f}" if isinstance(v, float) else html.escape(str(v))


def _table(sessions: Sequence[SessionFigures]) -> str:
    head = ("session", "cond", "delay s", "train C", "train E", "train AUC", "test C",
            "test E", "test AUC", "route iters", "target iters", "correct guess")
    rows = []
    for s in sessions:
        b = s.calibration.get("best", {})
        rows.append((s.name, s.condition, b.get("delay", ""), b.get("c", ""), b.get("e", ""),
                     b.get("auc", ""), s.testing.get("c", ""), s.testing.get("e", ""),
                     s.testing.get("auc", ""), len(s.route_steps), len(s.target_steps),
                     s.target_correct if s.target_correct is not None else ""))
    per_session = list(rows)
    for cond in sorted({s.condition for s in sessions}):
        group = [r for r, s in zip(per_session, sessions, strict=True) if s.condition == cond]
        means = [float(np.mean([g[i] for g in group if isinstance(g[i], float)]))
                 if any(isinstance(g[i], float) for g in group) else "" for i in range(2, 9)]
        rows.append((f"mean {cond}", cond, *means, "", "", ""))
    out = ["<table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"]
    out += ["<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in r) + "</tr>" for r in rows]
    return "\n".join(out) + "</table>"


def write_report(run_dirs: Sequence[Path], out_dir: Path) -> Path:
    """Analyse the recordings in ``run_dirs``; write ``out_dir/index.html`` and its PNGs."""
    sessions = [analyse(Path(d)) for d in run_dirs]
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = _figures(sessions, out_dir)
    per_delay = ""
    if len(sessions) == 1 and sessions[0].calibration.get("table"):
        rows = "".join(f"<tr><td>{r['delay']:.1f}</td><td>{r['auc']:.2f}</td>"
                       f"<td>{r['c']:.2f}</td><td>{r['e']:.2f}</td></tr>"
                       for r in sessions[0].calibration["table"])
        per_delay = ("<h2>Calibration per delay</h2><table><tr><th>delay s</th><th>AUC</th>"
                     f"<th>C</th><th>E</th></tr>{rows}</table>")
    body = "".join(f"<h2>{html.escape(t)}</h2><img src='{f}'>" for t, f in figs)
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>errloop report</title>"
            "<style>body{font-family:sans-serif;margin:2em}td,th{border:1px solid #ccc;"
            "padding:3px 8px}table{border-collapse:collapse}</style></head><body>"
            f"<h1>errloop report: {len(sessions)} session(s)</h1>"
            f"<h2>Sessions (Tables I/II)</h2>{_table(sessions)}{per_delay}{body}</body></html>")
    index = out_dir / "index.html"
    tmp = index.with_name("index.html.tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(index)
    return index
