"""The report's figures in the paper's layout, each with its data as CSV.

Fig. 5: grand averages at FCz per condition (zero-phase; the causal view in its own,
labelled figure) with the samples a cluster permutation test (MNE) finds significant, and
the time-frequency of E - C (Morlet, broadband CAR, baseline-corrected, %). Fig. 6: route
learning per subject on linear axes, complete iterations only. Fig. 7: target learning per
subject. A figure with an incomplete recording in it says so in its title.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from errloop.protocol.report import BAND_HZ, TF_BASELINE_S, SessionFigures  # noqa: E402
from errloop.protocol.report_tables import write_csv  # noqa: E402

__all__ = ["CLUSTER_ALPHA", "significant_samples", "write_figures"]

CLUSTER_ALPHA = 0.05
#: Sessions from which the test runs over sessions (sign flips) rather than over trials.
MIN_SESSIONS_FOR_GROUP_TEST = 6
COLOURS = {"V": "tab:blue", "VT": "tab:orange"}
#: Route learning's minimum steps on the paper's diamond.
OPTIMUM_STEPS = 3

Figure = tuple[str, str, str, str]  # title, caption, PNG name, CSV name


def _colour(condition: str) -> str:
    return COLOURS.get(condition, "tab:gray")


def _conditions(sessions: Sequence[SessionFigures]) -> list[str]:
    return sorted({s.condition for s in sessions})


def _incomplete(sessions: Sequence[SessionFigures]) -> str:
    names = [s.name for s in sessions if not s.complete]
    return f" — incomplete: {', '.join(names)}" if names else ""


def _save(fig: Any, path: Path) -> str:
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path.name


def significant_samples(group: Sequence[SessionFigures]) -> tuple[np.ndarray, str]:
    """Time samples of E - C inside a cluster with p < :data:`CLUSTER_ALPHA`, and the test.

    With enough sessions the test runs over sessions (one-sample, sign flips of each
    session's E - C); with fewer, over the pooled trials (error vs correct epochs)."""
    from mne.stats import permutation_cluster_1samp_test, permutation_cluster_test

    n_times = len(group[0].times)
    diffs = np.array([s.error - s.correct for s in group])
    diffs = diffs[np.isfinite(diffs).all(axis=1)]
    if len(diffs) >= MIN_SESSIONS_FOR_GROUP_TEST:
        _, clusters, p, _ = permutation_cluster_1samp_test(
            diffs, n_permutations=1024, tail=0, rng=0, out_type="mask", verbose="error")
        how = f"one-sample cluster permutation test over {len(diffs)} sessions"
    else:
        e = np.concatenate([s.epochs[s.labels] for s in group])
        c = np.concatenate([s.epochs[~s.labels] for s in group])
        if len(e) < 2 or len(c) < 2:
            return np.zeros(n_times, dtype=bool), "too few trials for a test"
        _, clusters, p, _ = permutation_cluster_test(
            [e, c], n_permutations=1000, rng=0, out_type="mask", verbose="error")
        how = f"cluster permutation test over trials ({len(e)} error vs {len(c)} correct)"
    mask = np.zeros(n_times, dtype=bool)
    for cluster, pv in zip(clusters, p, strict=True):
        if pv < CLUSTER_ALPHA:
            mask[cluster] = True  # a tuple of slices (1-D data) or a boolean mask
    return mask, f"{how}, p < {CLUSTER_ALPHA}"


def _spans(ax: Any, times: np.ndarray, mask: np.ndarray, colour: str) -> None:
    step = times[1] - times[0] if len(times) > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(times[a], times[b - 1] + step, color=colour, alpha=0.15, lw=0)


def _grand_average(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    conditions = _conditions(sessions)
    fig, axes = plt.subplots(1, len(conditions) + 1, figsize=(4.6 * (len(conditions) + 1), 3.6),
                             sharey=True, squeeze=False)
    axes = axes[0]
    rows, tests = [], []
    for ax, cond in zip(axes, conditions, strict=False):
        group = [s for s in sessions if s.condition == cond]
        t = group[0].times
        e = np.nanmean([s.error for s in group], 0)
        c = np.nanmean([s.correct for s in group], 0)
        mask, how = significant_samples(group)
        tests.append(f"{cond}: {how}")
        _spans(ax, t, mask, "k")
        ax.plot(t, e, color="tab:red", lw=1.2, label="error (E)")
        ax.plot(t, c, color="tab:green", lw=1.2, label="correct (C)")
        ax.plot(t, e - c, color="k", lw=2.0, label="E − C")
        ax.set_title(f"{cond}: {len(group)} session(s){_incomplete(group)}", fontsize=10)
        axes[-1].plot(t, e - c, color=_colour(cond), lw=2.0, label=f"E − C {cond}")
        _spans(axes[-1], t, mask, _colour(cond))
        rows += [{"condition": cond, "time_s": float(ti), "error_uv": float(a),
                  "correct_uv": float(b), "diff_uv": float(a - b), "significant": bool(m)}
                 for ti, a, b, m in zip(t, e, c, mask, strict=True)]
    if len(conditions) > 1:
        t = sessions[0].times
        d = np.nanmean([s.error - s.correct for s in sessions], 0)
        axes[-1].plot(t, d, color="k", lw=1.5, ls="--", label="E − C all sessions")
        rows += [{"condition": "all", "time_s": float(ti), "error_uv": math.nan,
                  "correct_uv": math.nan, "diff_uv": float(v), "significant": False}
                 for ti, v in zip(t, d, strict=True)]
    axes[-1].set_title("E − C per condition", fontsize=10)
    for ax in axes:
        ax.axvline(0, color="k", lw=0.6)
        ax.axhline(0, color="k", lw=0.4)
        ax.set_xlabel("time after the command (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_ylabel("FCz (µV)")
    fig.suptitle(f"Grand averages at FCz, zero-phase {BAND_HZ[0]:g}–{BAND_HZ[1]:g} Hz, CAR "
                 "(shaded: significant cluster)", fontsize=11)
    csv = "fig5_grand_average.csv"
    write_csv(rows, out / csv)
    caption = ("Mean over trials, then over sessions; zero-phase filter (offline analysis). "
               "Shaded: " + "; ".join(tests) + ".")
    png = _save(fig, out / "fig5_grand_average.png")
    return "Grand averages at FCz (Fig. 5a–c)", caption, png, csv


def _causal(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    rows = []
    for cond in _conditions(sessions):
        group = [s for s in sessions if s.condition == cond]
        t = group[0].times
        d = np.nanmean([s.error_causal - s.correct_causal for s in group], 0)
        ax.plot(t, d, color=_colour(cond), lw=2.0, label=f"E − C {cond}")
        rows += [{"condition": cond, "time_s": float(ti), "diff_uv": float(v)}
                 for ti, v in zip(t, d, strict=True)]
    ax.axvline(0, color="k", lw=0.6)
    ax.axhline(0, color="k", lw=0.4)
    ax.set_xlabel("time after the command (s)")
    ax.set_ylabel("FCz (µV)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"CAUSAL filter (the online decoder's view): delayed by the filter"
                 f"{_incomplete(sessions)}", fontsize=10)
    csv = "fig5_causal.csv"
    write_csv(rows, out / csv)
    return ("E − C at FCz through the causal filter (online view)",
            f"Causal {BAND_HZ[0]:g}–{BAND_HZ[1]:g} Hz Butterworth, as the decoder filters "
            "online: peaks appear later than in the zero-phase averages above.",
            _save(fig, out / "fig5_causal.png"), csv)


def _time_frequency(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    conditions = _conditions(sessions)
    fig, axes = plt.subplots(1, len(conditions), figsize=(5.2 * len(conditions), 3.6),
                             squeeze=False)
    rows, image = [], None
    for ax, cond in zip(axes[0], conditions, strict=True):
        group = [s for s in sessions if s.condition == cond]
        d = np.nanmean([s.tf_diff for s in group], 0)
        f, t = group[0].tf_freqs, group[0].tf_times
        image = ax.pcolormesh(t, f, d, cmap="RdBu_r", vmin=-40, vmax=40, shading="nearest")
        ax.add_patch(plt.Rectangle((1.0, 5.0), 0.5, 5.0, fill=False, ls="--", lw=1.0,
                                   color="k"))
        ax.axvline(0, color="k", lw=0.6)
        ax.set_title(f"{cond}: E − C power{_incomplete(group)}", fontsize=10)
        ax.set_xlabel("time after the command (s)")
        ax.set_ylabel("frequency (Hz)")
        rows += [{"condition": cond, "freq_hz": float(fi), "time_s": float(ti),
                  "diff_pct": float(d[i, j])}
                 for i, fi in enumerate(f) for j, ti in enumerate(t)]
    fig.colorbar(image, ax=axes[0].tolist(), label="E − C (% of baseline power)")
    csv = "fig5_time_frequency.csv"
    write_csv(rows, out / csv)
    return ("Time-frequency of E − C at FCz (Fig. 5d–f)",
            "Morlet wavelets (MNE, n_cycles = f/2, at least 2) on broadband CAR epochs; each "
            f"class's mean power in % of its baseline {TF_BASELINE_S[0]:g} to "
            f"{TF_BASELINE_S[1]:g} s, then E − C. Dashed box: 5–10 Hz, 1–1.5 s.",
            _save(fig, out / "fig5_time_frequency.png"), csv)


def _by_subject(sessions: Sequence[SessionFigures]) -> tuple[Any, np.ndarray, list[str]]:
    subjects = sorted({s.subject for s in sessions})
    ncols = min(4, len(subjects))
    nrows = math.ceil(len(subjects) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.4 * ncols, 2.6 * nrows + 0.6),
                             squeeze=False)
    for ax in axes.flat[len(subjects):]:
        ax.set_visible(False)
    return fig, axes.flat, subjects


def _learning_panels(sessions: Sequence[SessionFigures], steps: Callable[[SessionFigures],
                     list[int]], extra: Callable[[SessionFigures], dict[str, list[Any]]],
                     note: Callable[[list[SessionFigures]], str], marker: str
                     ) -> tuple[Any, list[dict[str, Any]]]:
    """One panel per subject: steps to the target per iteration of each of its sessions
    (linear axes, the 3-step optimum dashed); ``extra`` adds per-iteration CSV columns,
    ``note`` a line in the panel's title."""
    fig, axes, subjects = _by_subject(sessions)
    rows: list[dict[str, Any]] = []
    for ax, subject in zip(axes, subjects, strict=False):
        group = [s for s in sessions if s.subject == subject]
        for s in group:
            y = steps(s)
            x = np.arange(1, len(y) + 1)
            ax.plot(x, y, marker=marker, ms=3, lw=1.0, color=_colour(s.condition),
                    alpha=0.9 if len(group) < 3 else 0.5,
                    label=s.condition + ("" if s.complete else " (incomplete)"))
            columns = extra(s)
            rows += [{"session": s.name, "subject": subject, "condition": s.condition,
                      "iteration": int(i), "steps": int(v), "complete": s.complete,
                      **{k: c[i - 1] for k, c in columns.items()}}
                     for i, v in zip(x, y, strict=True)]
        ax.axhline(OPTIMUM_STEPS, color="k", lw=0.6, ls="--")
        ax.set_ylim(bottom=0)
        cut = "" if all(s.complete for s in group) else " (incomplete)"
        ax.set_title(f"{subject}{cut}\n{note(group)}".rstrip(), fontsize=9)
        ax.set_xlabel("iteration")
        ax.set_ylabel("steps to target")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            unique = dict(zip(labels, handles, strict=True))
            ax.legend(unique.values(), unique.keys(), fontsize=7)
    return fig, rows


def _route_learning(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    def note(group: list[SessionFigures]) -> str:
        cut = sum(s.route_truncated for s in group)
        return f"{cut} iteration(s) cut by the switch, not shown" if cut else ""

    fig, rows = _learning_panels(sessions, lambda s: s.route_steps, lambda s: {}, note, "o")
    fig.suptitle("Route learning per subject (iterations that reached the target; dashed: "
                 f"the 3-step optimum){_incomplete(sessions)}", fontsize=11)
    return _finish(fig, rows, out, "fig6_route_learning", "Route learning (Fig. 6)",
                   "Steps from the start to the target in each route-learning iteration that "
                   "reached its target; an iteration cut by the switch to target learning is "
                   "not a point.")


def _finish(fig: Any, rows: list[dict[str, Any]], out: Path, stem: str, title: str,
            caption: str) -> Figure:
    fig.tight_layout()
    write_csv(rows or [{"session": "", "iteration": "", "steps": ""}], out / f"{stem}.csv")
    return title, caption, _save(fig, out / f"{stem}.png"), f"{stem}.csv"


def _target_learning(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    def note(group: list[SessionFigures]) -> str:
        shares = [s.target_correct for s in group if s.target_correct is not None]
        return f"correct guess {100 * np.mean(shares):.0f}% of steps" if shares else ""

    fig, rows = _learning_panels(
        sessions, lambda s: s.target_steps,
        lambda s: {"correct_guess_share": s.target_correct_share}, note, "s")
    fig.suptitle(f"Target learning per subject{_incomplete(sessions)}", fontsize=11)
    return _finish(fig, rows, out, "fig7_target_learning", "Target learning (Fig. 7)",
                   "Steps to the person's target per target-learning iteration; the title "
                   "gives the share of steps taken on the right guess.")


def _running_auc(sessions: Sequence[SessionFigures], out: Path) -> Figure:
    fig, axes, subjects = _by_subject(sessions)
    rows = []
    for ax, subject in zip(axes, subjects, strict=False):
        titles = []
        delay_ax = ax.twinx()  # the delay the decisions followed (latency tracking)
        for s in (s for s in sessions if s.subject == subject and s.transfer is not None):
            t = s.transfer
            ax.plot(t.running_trials, t.running, lw=1.0, color=_colour(s.condition),
                    label=s.condition + ("" if s.complete else " (incomplete)"))
            delay_ax.plot(t.running_trials, 1e3 * (t.delays - t.calibrated_delay), lw=0.7,
                          ls=":", color=_colour(s.condition))
            titles.append(f"{s.condition}: static {t.static_auc:.2f}, within "
                          f"{t.within_auc:.2f}, online {t.online_auc:.2f}")
            rows += [{"session": s.name, "subject": subject, "condition": s.condition,
                      "trial": int(k), "running_auc": float(v), "delay_s": float(d),
                      "static_auc": t.static_auc, "within_auc": t.within_auc,
                      "online_auc": t.online_auc}
                     for k, v, d in zip(t.running_trials, t.running, t.delays, strict=True)]
        ax.axhline(0.5, color="k", lw=0.6, ls="--")
        ax.set_ylim(0.3, 1.0)
        ax.set_title(f"{subject}\n" + "\n".join(titles), fontsize=8)
        ax.set_xlabel("testing trial")
        ax.set_ylabel("online AUC, last 100 moves")
        delay_ax.set_ylabel("delay after the calibrated one, ms (dotted)", fontsize=7)
        delay_ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Decoder over the session{_incomplete(sessions)}", fontsize=11)
    fig.tight_layout()
    csv = "decoder_running_auc.csv"
    write_csv(rows or [{"session": "", "trial": "", "running_auc": ""}], out / csv)
    return ("Decoder over the session and its 1-D -> 2-D transfer",
            "The online decoder's AUC over the last 100 testing moves, and dotted how much "
            "later than the calibrated delay each decision looked (0 for a frozen decoder; "
            "with latency tracking the tracked offsets' mean under their weights). Titles: "
            "the training decoder (frozen) on the testing moves, a decoder cross-validated "
            "within route learning at the same delay, and the online scores (adaptive or "
            "not).",
            _save(fig, out / "decoder_running_auc.png"), csv)


def write_figures(sessions: Sequence[SessionFigures], out: Path) -> list[Figure]:
    """Draw every figure into ``out``; returns (title, caption, PNG, CSV) per figure."""
    return [_grand_average(sessions, out), _causal(sessions, out),
            _time_frequency(sessions, out), _route_learning(sessions, out),
            _target_learning(sessions, out), _running_auc(sessions, out)]
