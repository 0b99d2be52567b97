"""What a study run produces: per-condition statistics, a table of every iteration of every
run (Parquet, or CSV on request), the paper's Fig. 3 / Fig. 4 as PNG and a Markdown table of
our numbers next to the paper's.

Statistics pool both targets: route-learning point k is over every (simulation, target)
pair's k-th iteration of that target (the two targets' maps learn independently).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from errloop.sims.study.simulation import Condition, StudyResult

__all__ = [
    "ConditionSummary",
    "comparison_rows",
    "comparison_table",
    "plot_accuracy",
    "plot_route",
    "plot_target",
    "route_table",
    "summarise",
    "target_table",
    "write_outputs",
    "write_table",
]

#: Converged = mean steps at most this many times the optimum and mean best-route length
#: within this much of it.
CONVERGED_STEPS_FACTOR = 2.0
CONVERGED_ROUTE_MARGIN = 0.5


@dataclass
class ConditionSummary:
    condition: Condition
    optimum: int
    #: Per iteration (route learning): mean, SD of steps; mean, SD of best-route length; share
    #: of runs that have a route.
    steps_mean: np.ndarray
    steps_sd: np.ndarray
    route_mean: np.ndarray
    route_sd: np.ndarray
    route_share: np.ndarray
    first_mean: float
    first_median: float
    first_sd: float
    converged_iteration: int | None
    #: Per target-learning iteration: mean, SD of steps and of % correct-guess steps.
    target_steps_mean: np.ndarray
    target_steps_sd: np.ndarray
    target_correct_mean: np.ndarray
    target_correct_sd: np.ndarray
    target_mean: float
    target_sd: float
    target_optimal_share: float
    target_correct: float
    capped: int

    def to_dict(self) -> dict[str, Any]:
        def clean(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return [clean(x) for x in v.tolist()]
            if isinstance(v, float) and not np.isfinite(v):
                return None
            return v

        return {
            "condition": self.condition.name, "correct_rate": self.condition.correct_rate,
            "error_rate": self.condition.error_rate, "use_errp": self.condition.use_errp,
            **{k: clean(v) for k, v in vars(self).items() if k != "condition"},
        }


def _nan_stats(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    count = np.sum(~np.isnan(x), axis=axis)
    total = np.nansum(x, axis=axis)
    mean = np.divide(total, count, out=np.full(count.shape, np.nan), where=count > 0)
    dev = np.nansum((x - mean) ** 2, axis=axis)
    sd = np.divide(dev, count - 1, out=np.full(count.shape, np.nan), where=count > 1)
    return mean, np.sqrt(sd)


def summarise(result: StudyResult) -> list[ConditionSummary]:
    """One :class:`ConditionSummary` per condition of ``result``."""
    r, grid = result.results, result.settings.grid()
    targets = grid.targets(result.settings.targets)
    optimum = int(min(grid.distances(t)[grid.index[grid.start]] for t in targets))
    out = []
    for c, cond in enumerate(result.conditions):
        rows = r.condition == c
        steps = r.route_steps[rows].astype(float)
        steps[steps < 0] = np.nan
        steps = steps.reshape(-1, steps.shape[-1])
        best = r.route_best[rows].reshape(-1, steps.shape[-1])
        best[np.isnan(steps)] = np.nan
        steps_mean, steps_sd = _nan_stats(steps)
        route_mean, route_sd = _nan_stats(best)
        ran = ~np.isnan(steps)
        route_share = np.divide((~np.isnan(best)).sum(0), ran.sum(0),
                                out=np.full(steps.shape[1], np.nan), where=ran.sum(0) > 0)
        first = steps[:, 0][~np.isnan(steps[:, 0])]
        converged = np.flatnonzero(
            (steps_mean <= CONVERGED_STEPS_FACTOR * optimum)
            & (route_mean <= optimum + CONVERGED_ROUTE_MARGIN))
        t_steps = r.target_steps[rows].astype(float)
        t_correct = r.target_correct[rows].astype(float)
        t_steps[t_steps < 0] = np.nan
        t_correct[np.isnan(t_steps)] = np.nan
        share = 100.0 * t_correct / t_steps
        ts_mean, ts_sd = _nan_stats(t_steps)
        tc_mean, tc_sd = _nan_stats(share)
        done = t_steps[~np.isnan(t_steps)]
        out.append(ConditionSummary(
            condition=cond, optimum=optimum,
            steps_mean=steps_mean, steps_sd=steps_sd, route_mean=route_mean, route_sd=route_sd,
            route_share=route_share,
            first_mean=float(first.mean()) if first.size else np.nan,
            first_median=float(np.median(first)) if first.size else np.nan,
            first_sd=float(first.std(ddof=1)) if first.size > 1 else np.nan,
            converged_iteration=int(converged[0]) + 1 if converged.size else None,
            target_steps_mean=ts_mean, target_steps_sd=ts_sd,
            target_correct_mean=tc_mean, target_correct_sd=tc_sd,
            target_mean=float(done.mean()) if done.size else np.nan,
            target_sd=float(done.std(ddof=1)) if done.size > 1 else np.nan,
            target_optimal_share=(float(np.isin(done, (optimum, optimum + 2)).mean())
                                  if done.size else np.nan),
            target_correct=float(np.nanmean(share)) if done.size else np.nan,
            capped=int(r.capped[rows].sum()),
        ))
    return out


# ------------------------------------------------------------------- comparison table


def _find(summaries: list[ConditionSummary], p: float | None) -> ConditionSummary | None:
    for s in summaries:
        c = s.condition
        if p is None and not c.use_errp:
            return s
        if p is not None and c.use_errp and c.correct_rate == p and c.error_rate == p:
            return s
    return None


def comparison_rows(summaries: list[ConditionSummary]) -> list[dict[str, str]]:
    """The paper's stated numbers (spec §6) next to ours, for the conditions that were run.

    ``agrees`` is "yes" or "no"; each row's tolerance is in its ``check`` column.
    """
    rows: list[dict[str, str]] = []

    def add(cond: str, quantity: str, paper: str, reference: str, ours: str, ok: bool,
            check: str) -> None:
        rows.append({"condition": cond, "quantity": quantity, "paper": paper,
                     "reference": reference, "errloop": ours,
                     "agrees": "yes" if ok else "no", "check": check})

    base, p100, p80, p60 = (_find(summaries, p) for p in (None, 1.0, 0.8, 0.6))
    if base:
        add(base.condition.name, "route: 1st iteration, median steps", "~80",
            "81 (exact random walk)", f"{base.first_median:.0f}",
            abs(base.first_median - 80) <= 0.15 * 80, "within 15% of 80")
        add(base.condition.name, "route: 1st iteration, mean ± SD steps", "—",
            "115.4 (exact random walk)", f"{base.first_mean:.1f} ± {base.first_sd:.1f}",
            abs(base.first_mean - 115.4) <= 0.15 * 115.4, "within 15% of 115.4")
    if p100:
        add(p100.condition.name, "route: 1st iteration, mean ± SD steps", "~20", "≤ 30",
            f"{p100.first_mean:.1f} ± {p100.first_sd:.1f}", abs(p100.first_mean - 20) <= 5,
            "within 5 steps of 20")
        if base:
            add(p100.condition.name, "route: 1st-iteration SD vs simple Q-learning",
                "much less variability", "—", f"{p100.first_sd:.1f} vs {base.first_sd:.1f}",
                p100.first_sd < 0.5 * base.first_sd, "below half of the baseline's SD")
    if p80 and p100:
        add(p80.condition.name, "route: 1st iteration, mean steps", "very close to 100%", "—",
            f"{p80.first_mean:.1f} (100%: {p100.first_mean:.1f})",
            p80.first_mean <= 1.5 * p100.first_mean, "at most 1.5 × the 100% mean")
    if p60 and base:
        add(p60.condition.name, "route: 1st iteration, mean steps", "beats simple Q-learning",
            "—", f"{p60.first_mean:.1f} (baseline: {base.first_mean:.1f})",
            p60.first_mean < 0.75 * base.first_mean, "below 0.75 × the baseline's mean")
    if p60:
        it = p60.converged_iteration
        add(p60.condition.name, "route: iteration reaching the optimum",
            "~9 (online experiment)", "about 10", "never" if it is None else str(it),
            it is not None and it <= 12,
            f"mean steps ≤ {CONVERGED_STEPS_FACTOR:g} × optimum and best route ≤ optimum + "
            f"{CONVERGED_ROUTE_MARGIN:g}, by iteration 12")
    if p100:
        add(p100.condition.name, "target: iterations with 3 or 5 steps", "3 or 5 steps", "96%",
            f"{100 * p100.target_optimal_share:.0f}% (mean {p100.target_mean:.1f} steps)",
            p100.target_optimal_share >= 0.9, "at least 90%")
    if p80:
        add(p80.condition.name, "target: mean steps", "7", "7.5", f"{p80.target_mean:.1f}",
            6.0 <= p80.target_mean <= 8.5, "6 to 8.5")
    if p60:
        add(p60.condition.name, "target: mean steps", "~15", "15.2", f"{p60.target_mean:.1f}",
            12.0 <= p60.target_mean <= 17.0, "12 to 17")
        add(p60.condition.name, "target: % correct-guess steps", "~70%", "71%",
            f"{p60.target_correct:.0f}%", 65.0 <= p60.target_correct <= 78.0, "65% to 78%")
    return rows


def comparison_table(summaries: list[ConditionSummary]) -> str:
    """Markdown: our numbers next to the paper's and the reference implementation's."""
    rows = comparison_rows(summaries)
    head = ["condition", "quantity", "paper", "reference", "errloop", "agrees", "check"]
    titles = ["condition", "quantity", "paper", "expected (spec)", "errloop", "agrees", "check"]
    lines = ["| " + " | ".join(titles) + " |", "|" + "---|" * len(head)]
    for row in rows:
        lines.append("| " + " | ".join(row[h] for h in head) + " |")
    if any(row["agrees"] == "no" for row in rows):
        lines.append("")
        lines.append("Rows marked *no* differ from the paper; README.md, section "
                     "\"Simulation study\", lists the open choices that move each number.")
    lines.append("")
    lines.append("| condition | 1st iteration steps (mean ± SD, median) | converged at "
                 "| target-learning steps (mean ± SD) | correct-guess steps |")
    lines.append("|---|---|---|---|---|")
    for s in summaries:
        conv = "—" if s.converged_iteration is None else str(s.converged_iteration)
        target = ("—" if np.isnan(s.target_mean)
                  else f"{s.target_mean:.1f} ± {s.target_sd:.1f}")
        correct = "—" if np.isnan(s.target_correct) else f"{s.target_correct:.0f}%"
        lines.append(f"| {s.condition.name} | {s.first_mean:.1f} ± {s.first_sd:.1f}, "
                     f"{s.first_median:.0f} | {conv} | {target} | {correct} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures


def _colours(n: int) -> list[Any]:
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    return [cmap(x) for x in np.linspace(0.0, 0.85, n)]


def _band(ax: Any, x: np.ndarray, mean: np.ndarray, sd: np.ndarray, colour: Any,
          label: str, upper: float = np.inf) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.plot(x, mean, "o-", color=colour, label=label, markersize=3)
    ax.fill_between(x, np.maximum(mean - sd, 0), np.minimum(mean + sd, upper), color=colour,
                    alpha=0.15, lw=0)


def _figure(ncols: int) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2 * ncols, 4.0), layout="constrained")
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def _save(fig: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=130)
    os.replace(tmp, path)


def plot_route(summaries: list[ConditionSummary], path: Path) -> None:
    """Fig. 3: steps to target and best-route length per iteration, mean ± SD."""
    fig, (a, b) = _figure(2)
    for s, colour in zip(summaries, _colours(len(summaries)), strict=True):
        x = np.arange(1, len(s.steps_mean) + 1)
        _band(a, x, s.steps_mean, s.steps_sd, colour, s.condition.name)
        _band(b, x, s.route_mean, s.route_sd, colour, s.condition.name)
    opt = summaries[0].optimum
    for ax, title in ((a, "Steps from start to target"), (b, "Length of the best route")):
        ax.axhline(opt, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("iteration")
        ax.set_ylabel("steps")
        ax.set_title(title)
        ax.set_ylim(bottom=0)
    a.legend(frameon=False)
    fig.suptitle("Route learning (mean ± SD over simulations)")
    _save(fig, path)


def plot_target(summaries: list[ConditionSummary], path: Path) -> None:
    """Fig. 4: steps to target and % of steps with the correct guess per iteration."""
    fig, (a, b) = _figure(2)
    colours = _colours(len(summaries))  # the same colour per condition as in Fig. 3
    shown = [(s, c) for s, c in zip(summaries, colours, strict=True)
             if s.condition.use_errp and len(s.target_steps_mean)]
    for s, colour in shown:
        x = np.arange(1, len(s.target_steps_mean) + 1)
        _band(a, x, s.target_steps_mean, s.target_steps_sd, colour, s.condition.name)
        _band(b, x, s.target_correct_mean, s.target_correct_sd, colour, s.condition.name,
              upper=100.0)
    if shown:
        a.axhline(shown[0][0].optimum, color="grey", lw=0.8, ls="--")
    a.set_title("Steps from start to target")
    a.set_ylabel("steps")
    b.set_title("Steps with the correct guessed target")
    b.set_ylabel("%")
    b.set_ylim(0, 105)
    for ax in (a, b):
        ax.set_xlabel("iteration")
    a.set_ylim(bottom=0)
    if shown:
        a.legend(frameon=False)
    fig.suptitle("Target learning (mean ± SD over simulations)")
    _save(fig, path)


def plot_accuracy(summaries: list[ConditionSummary], path: Path) -> bool:
    """For sweeps: the headline numbers against the critic's accuracy (False: < 2 accuracies)."""
    acc = [s for s in summaries
           if s.condition.use_errp and s.condition.correct_rate == s.condition.error_rate]
    if len(acc) < 2:
        return False
    acc.sort(key=lambda s: s.condition.correct_rate)
    x = 100 * np.array([s.condition.correct_rate for s in acc])
    fig, (a, b, c) = _figure(3)
    a.errorbar(x, [s.first_mean for s in acc], [s.first_sd for s in acc], fmt="o-", capsize=3)
    a.set_title("Route learning: 1st-iteration steps")
    b.errorbar(x, [s.target_mean for s in acc], [s.target_sd for s in acc], fmt="o-",
               capsize=3)
    b.set_title("Target learning: steps")
    c.plot(x, [s.target_correct for s in acc], "o-")
    c.set_title("Target learning: correct-guess steps (%)")
    base = _find(summaries, None)
    if base:
        a.axhline(base.first_mean, color="grey", ls="--", lw=0.8, label="simple Q-learning")
        a.legend(frameon=False)
    for ax in (a, b, c):
        ax.set_xlabel("ErrP detection accuracy (%)")
    _save(fig, path)
    return True


# ------------------------------------------------------------------------------ files


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


#: Formats of the per-iteration tables: columnar Parquet (default), or CSV.
TABLE_FORMATS = ("parquet", "csv")


def _column_table(columns: dict[str, Any]) -> Any:
    import pyarrow as pa

    return pa.table({k: v if isinstance(v, pa.Array) else pa.array(v)
                     for k, v in columns.items()})


def _condition_columns(result: StudyResult, k: np.ndarray) -> dict[str, Any]:
    import pyarrow as pa

    cond = result.results.condition[k]
    names = pa.array([c.name for c in result.conditions], type=pa.string())
    return {"condition": pa.DictionaryArray.from_arrays(pa.array(cond.astype(np.int32)), names),
            "correct_rate": np.array([c.correct_rate for c in result.conditions])[cond],
            "error_rate": np.array([c.error_rate for c in result.conditions])[cond],
            "sim": result.sim[k].astype(np.int64)}


def route_table(result: StudyResult) -> Any:
    """One row per route-learning iteration of every simulation (a pyarrow Table)."""
    import pyarrow as pa

    r, grid = result.results, result.settings.grid()
    numbers = np.array([grid.number(t) for t in grid.targets(result.settings.targets)])
    k, t, i = np.nonzero(r.route_steps >= 0)  # C order: simulation, target, iteration
    best = np.round(r.route_best[k, t, i], 4)
    return _column_table({**_condition_columns(result, k), "target": numbers[t],
                          "iteration": i + 1, "steps": r.route_steps[k, t, i],
                          "best_route_length": pa.array(best, mask=np.isnan(best))})


def target_table(result: StudyResult) -> Any:
    """One row per target-learning iteration of every simulation (a pyarrow Table)."""
    r, grid = result.results, result.settings.grid()
    numbers = np.array([grid.number(t) for t in grid.targets(result.settings.targets)])
    k, i = np.nonzero(r.target_steps >= 0)
    return _column_table({**_condition_columns(result, k), "iteration": i + 1,
                          "target": numbers[r.target_person[k, i]],
                          "steps": r.target_steps[k, i],
                          "correct_guess_steps": r.target_correct[k, i]})


def write_table(table: Any, path: Path) -> None:
    """A pyarrow Table as Parquet (``.parquet``) or CSV (``.csv``), atomically."""
    tmp = path.with_name(f".{path.name}.tmp")
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, tmp)
    elif path.suffix == ".csv":
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, tmp)
    else:
        raise ValueError(f"table format must be one of {TABLE_FORMATS}, got {path.suffix!r}")
    os.replace(tmp, path)


def write_outputs(result: StudyResult, out_dir: Path, table_format: str = "parquet"
                  ) -> tuple[list[ConditionSummary], list[Path]]:
    """Everything into ``out_dir``: the per-iteration tables (``route_runs`` and
    ``target_runs`` in ``table_format``), figures, ``comparison.md``, ``summary.json``."""
    if table_format not in TABLE_FORMATS:
        raise ValueError(f"table format must be one of {TABLE_FORMATS}, got {table_format!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = summarise(result)
    written = []
    for name, table in (("route_runs", route_table(result)),
                        ("target_runs", target_table(result))):
        path = out_dir / f"{name}.{table_format}"
        write_table(table, path)
        written.append(path)
    _write_text(out_dir / "comparison.md", comparison_table(summaries))
    written.append(out_dir / "comparison.md")
    settings = result.settings
    meta = {"seed": result.seed, "sims": settings.sims,
            "route_iterations": settings.route_iterations,
            "target_iterations": settings.target_iterations, "radius": settings.radius,
            "targets": settings.targets, "max_steps": settings.max_steps,
            "learning": vars(settings.learning),
            "conditions": [s.to_dict() for s in summaries],
            "comparison": comparison_rows(summaries)}
    _write_text(out_dir / "summary.json", json.dumps(meta, indent=1) + "\n")
    written.append(out_dir / "summary.json")
    plot_route(summaries, out_dir / "fig3_route_learning.png")
    written.append(out_dir / "fig3_route_learning.png")
    if any(s.condition.use_errp for s in summaries) and settings.target_iterations:
        plot_target(summaries, out_dir / "fig4_target_learning.png")
        written.append(out_dir / "fig4_target_learning.png")
    if plot_accuracy(summaries, out_dir / "accuracy.png"):
        written.append(out_dir / "accuracy.png")
    return summaries, written
