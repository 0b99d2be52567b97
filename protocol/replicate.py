"""The paper's online experiment for the eight synthetic subjects: plan, run, tabulate.

Every run is a normal closed-loop session on the simulated devices in virtual time, in
its own run folder. Its seed (session and synthetic EEG) comes from the subject, the
condition and a base seed through :func:`run_seed`, so no two runs share their random
draws and a run's numbers never depend on which other runs, workers or schedulers ran with
it. Runs go through joblib (processes locally, or a Dask cluster through joblib's Dask
backend); an output folder that already holds some runs of the same plan and config keeps
the finished ones and resumes the interrupted ones.
"""

from __future__ import annotations

import contextlib
import json
import math
import tomllib
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.paper_results import PUBLISHED
from errloop.core.recording.session_recording import RECORDING_NAME
from errloop.core.runtime.config import ConfigError, parse_config, to_toml
from errloop.protocol.report import SessionFigures, analyse, report_sessions, session_row
from errloop.protocol.report_tables import PAPER_COLUMNS, paper_values, write_csv
from errloop.protocol.session import resume_session, run_session

__all__ = ["CONDITION_CHOICES", "SIM_PARAMS", "RunSpec", "apply_settings", "plan_runs",
           "replicate", "run_config", "run_seed", "sim_params", "table_row"]

CONDITION_CHOICES = ("paper", "V", "VT", "both")
#: Keys the plan sets for each run: ``--set`` may not change them.
PLANNED_KEYS = {("session", k) for k in ("name", "subject", "condition", "seed", "output_dir")}
PLANNED_KEYS.add(("devices", "amplifier"))
#: Parameters of the simulated amplifier every run may be given (``--sim``): the slow drifts
#: of :mod:`errloop.sims.subjects.eeg` (per hour of session). Seed, subject and condition are
#: the plan's.
SIM_PARAMS = ("errp_drift", "latency_drift", "noise_drift")


@dataclass(frozen=True)
class RunSpec:
    subject: str
    condition: str
    base_seed: int

    @property
    def seed(self) -> int:
        return run_seed(self.subject, self.condition, self.base_seed)

    @property
    def name(self) -> str:
        return f"{self.subject}-{self.condition}-seed{self.base_seed}"


def run_seed(subject: str, condition: str, base_seed: int) -> int:
    """The seed of one run: ``SeedSequence([base_seed, subject number, 0 for V / 1 for VT])``'s
    first 31-bit word. Stable across versions and machines (numpy's SeedSequence is)."""
    number = int(subject.upper().lstrip("S"))
    words = np.random.SeedSequence([base_seed, number, ("V", "VT").index(condition)])
    return int(words.generate_state(1, dtype=np.uint32)[0] >> 1)


def plan_runs(subjects: Sequence[str], conditions: str, seeds: int, base_seed: int = 0
              ) -> list[RunSpec]:
    """Subjects x conditions x base seeds ``base_seed .. base_seed + seeds - 1``.

    ``conditions``: "paper" (each subject in its condition of the paper), "V", "VT" or
    "both" (each subject in both)."""
    if conditions not in CONDITION_CHOICES:
        raise ValueError(f"conditions must be one of {', '.join(CONDITION_CHOICES)}, "
                         f"got {conditions!r}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    if base_seed < 0:
        raise ValueError(f"the base seed must be >= 0, got {base_seed}")
    unknown = [s for s in subjects if s.upper() not in PUBLISHED]
    if unknown or not subjects:
        raise ValueError(f"unknown subject(s) {', '.join(unknown) or '(none given)'}; "
                         f"subjects are {', '.join(sorted(PUBLISHED))}")
    runs = []
    for subject in dict.fromkeys(s.upper() for s in subjects):
        paper = PUBLISHED[subject].condition
        conds = {"paper": (paper,), "both": ("V", "VT")}.get(conditions, (conditions,))
        runs += [RunSpec(subject, c, base_seed + k) for c in conds for k in range(seeds)]
    return runs


def _toml_value(text: str) -> Any:
    """A ``--set`` value: any TOML value, or else the text as a string (``=both``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_settings(settings: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``SECTION.KEY=VALUE`` items as config sections; the config checks them when a run's
    config is built (:func:`run_config`)."""
    out: dict[str, dict[str, Any]] = {}
    for item in settings:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name or "." in name:
            raise ConfigError([f"--set: expected SECTION.KEY=VALUE, got {item!r}"])
        if (section, name) in PLANNED_KEYS:
            raise ConfigError([f"--set: {section}.{name} is set per run by replicate"])
        out.setdefault(section, {})[name] = _toml_value(value.strip())
    return out


def sim_params(text: str) -> str:
    """``--sim`` (``errp_drift=-0.3&latency_drift=0.1``) checked and normalised: known keys,
    numbers, each once; "" for none."""
    try:
        pairs = urllib.parse.parse_qsl(text, keep_blank_values=True, strict_parsing=bool(text))
    except ValueError:
        raise ConfigError([f"--sim: expected KEY=VALUE&..., got {text!r}"]) from None
    problems = []
    keys = [k for k, _ in pairs]
    for key, value in pairs:
        if key not in SIM_PARAMS:
            problems.append(f"--sim: unknown parameter {key!r}; expected {', '.join(SIM_PARAMS)}")
        elif keys.count(key) > 1:
            problems.append(f"--sim: {key} given twice")
        else:
            try:
                float(value)
            except ValueError:
                problems.append(f"--sim: {key}={value!r} is not a number")
    if problems:
        raise ConfigError(sorted(set(problems)))
    return urllib.parse.urlencode(pairs)


def run_config(spec: RunSpec, settings: dict[str, dict[str, Any]], runs_dir: Path,
               sim: str = "") -> str:
    """The TOML of one run's config (validated: a bad ``--set`` raises ConfigError);
    ``sim``: extra simulated-amplifier parameters (:func:`sim_params`)."""
    amplifier = f"sim://?seed={spec.seed}" + (f"&{sim}" if sim else "")
    data: dict[str, dict[str, Any]] = {
        "session": {"name": spec.name, "subject": spec.subject, "condition": spec.condition,
                    "seed": spec.seed, "output_dir": str(runs_dir)},
        "devices": {"amplifier": amplifier, "manipulator": "sim://",
                    "vibrotactile": "sim://", "camera": ""},
    }
    for section, values in settings.items():
        data.setdefault(section, {}).update(values)
    text = to_toml(data)
    try:
        parse_config(text, source="--set")
    except ConfigError as exc:
        # the problems name the section and key; the generated file's line numbers would not
        # help whoever typed the --set
        raise ConfigError([_without_line(p) for p in exc.problems]) from None
    return text


def _without_line(problem: str) -> str:
    head, sep, rest = problem.partition(": ")
    return f"--set: {rest}" if sep and head.startswith("--set:") else problem


def _run_one(spec: RunSpec, text: str, runs_dir: Path) -> SessionFigures:
    """Run (or resume, or reuse) one session and analyse its recording."""
    config = parse_config(text, source=spec.name)
    run_dir = runs_dir / spec.name
    if (run_dir / RECORDING_NAME).exists():
        stored = json.loads((run_dir / "config.json").read_text())
        if stored != config.to_dict():
            raise FileExistsError(f"{run_dir} holds a run with another config; use another "
                                  "output folder")
        if not (run_dir / "summary.json").exists():
            resume_session(run_dir)
    else:
        run_session(config, run_dir=run_dir)
    return analyse(run_dir)


def table_row(spec: RunSpec, fig: SessionFigures) -> dict[str, Any]:
    """A run's row of ``tables.csv``: its numbers and its subject's published ones."""
    row: dict[str, Any] = {"run": spec.name, "subject": spec.subject,
                           "condition": spec.condition, "base_seed": spec.base_seed,
                           "seed": spec.seed,
                           "status": "complete" if fig.complete else "incomplete"}
    row.update(session_row(fig))
    paper = paper_values(spec.subject)
    row["paper_condition"] = paper[0] if paper else ""
    for col in PAPER_COLUMNS:
        row[f"paper_{col}"] = paper[1][col] if paper else math.nan
    return row


def _parallel(jobs: Sequence[Any], n_jobs: int, scheduler: str | None,
              connect_timeout: float, progress: Callable[[int, int], None] | None
              ) -> list[Any]:
    import joblib

    results: list[Any] = []
    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            from dask.distributed import Client

            stack.enter_context(Client(scheduler, timeout=connect_timeout))
            stack.enter_context(joblib.parallel_config(backend="dask"))
            n_jobs = -1
        if n_jobs == 1 and scheduler is None:
            stream = (f(*a) for f, a, _ in jobs)
        else:
            stream = joblib.Parallel(n_jobs=n_jobs, return_as="generator")(jobs)
        for result in stream:
            results.append(result)
            if progress is not None:
                progress(len(results), len(jobs))
    return results


def replicate(
    runs: Sequence[RunSpec],
    out_dir: Path,
    settings: Sequence[str] = (),
    *,
    sim: str = "",
    n_jobs: int = 1,
    scheduler: str | None = None,
    connect_timeout: float = 30.0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[dict[str, Any]], Path]:
    """Run ``runs`` into ``out_dir/runs``; write ``out_dir/tables.csv`` and ``out_dir/report``.

    ``settings`` (``SECTION.KEY=VALUE``) and ``sim`` (simulated-amplifier parameters, e.g.
    ``"errp_drift=-0.3&noise_drift=1"``) apply to every run. Returns the table rows and the
    report's index page. ``progress(done, total)`` counts finished runs."""
    if not runs:
        raise ValueError("nothing to run")
    sections = apply_settings(settings)
    sim = sim_params(sim)
    runs_dir = Path(out_dir) / "runs"
    texts = [run_config(spec, sections, runs_dir, sim) for spec in runs]  # every error up front
    runs_dir.mkdir(parents=True, exist_ok=True)
    import joblib

    jobs = [joblib.delayed(_run_one)(spec, text, runs_dir)
            for spec, text in zip(runs, texts, strict=True)]
    figures = _parallel(jobs, n_jobs, scheduler, connect_timeout, progress)
    rows = [table_row(spec, fig) for spec, fig in zip(runs, figures, strict=True)]
    write_csv(rows, Path(out_dir) / "tables.csv")
    index = report_sessions(figures, Path(out_dir) / "report")
    return rows, index

