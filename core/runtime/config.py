"""Session configuration: a TOML file validated into typed sections.

Every section is a dataclass whose defaults are the paper's values (see
``docs`` and the paper spec); field metadata carries ranges, choices and help. Errors
name the file, the line, the key and what was expected, and all of them are reported at
once, so a user fixes a config in one pass.

To add a parameter: add a field to the section dataclass (with ``param(...)``).
To add a section: add a dataclass and a field of that type to :class:`SessionConfig`.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin

import tomli_w

from errloop.core.runtime.errors import ConfigError

__all__ = [
    "CalibrationConfig",
    "ConfigError",
    "DecodingConfig",
    "DevicesConfig",
    "FaultsConfig",
    "FeedbackConfig",
    "GuiConfig",
    "LearningConfig",
    "RobotConfig",
    "SessionConfig",
    "SessionSection",
    "TestingConfig",
    "TrainingConfig",
    "config_fields",
    "load_config",
    "param",
    "parse_config",
    "to_toml",
]

T = TypeVar("T")


def param(
    default: Any = dataclasses.MISSING,
    *,
    help: str = "",
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A config field with validation metadata."""
    meta = {"help": help, "min": min, "max": max, "choices": choices}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


# ------------------------------------------------------------------------------ sections


@dataclass
class SessionSection:
    name: str = param("errloop-session", help="Name of the session (used in the run folder)")
    subject: str = param("S01", help="Subject id; for simulated EEG also the synthetic preset")
    condition: str = param("VT", choices=("V", "VT"), help="Feedback: visual, or visual+tactile")
    seed: int = param(0, min=0, help="Seed for every random choice of the session")
    output_dir: str = param("runs", help="Folder in which each run gets its own subfolder")


@dataclass
class DevicesConfig:
    amplifier: str = param("sim://", help="EEG source URL, e.g. sim://, lsl://?name=gUSBamp")
    manipulator: str = param("sim://", help="Robot URL, e.g. sim://, ur5+udp://127.0.0.1:30010")
    vibrotactile: str = param("sim://", help="Cuffs URL, e.g. sim://, serial:///dev/ttyUSB0")
    camera: str = param("", help="Camera URL; empty for none")


@dataclass
class TrainingConfig:
    trials: int = param(600, min=1, help="Moves in the training phase")
    grid_length: int = param(7, min=3, help="Cells of the 1-D grid (odd)")
    orientations: list[str] = param(
        default_factory=lambda: ["horizontal", "vertical", "horizontal", "vertical"],
        help="Orientation of each sub-session; trials are split evenly between them",
    )
    error_rate: float = param(0.25, min=0.0, max=1.0, help="Share of pre-programmed error moves")
    inter_move_s: float = param(2.5, min=0.1, help="Seconds between consecutive moves")


@dataclass
class CalibrationConfig:
    delays_s: list[float] = param(
        default_factory=lambda: [round(0.1 * i, 1) for i in range(11)],
        help="Candidate epoch delays after the onset marker",
    )
    window_s: float = param(0.8, min=0.1, max=3.0, help="Epoch length")
    folds: int = param(10, min=2, help="Stratified cross-validation folds")
    review: str = param("auto", choices=("auto", "operator"),
                        help="Accept the calibration automatically or ask the operator")
    min_auc: float = param(0.0, min=0.0, max=1.0,
                           help="In auto review: re-run training once if the CV AUC is below this")
    decoder: str = param("paper", choices=("paper", "xdawn", "best"),
                         help="ErrP decoder; best = the higher CV AUC of paper and xdawn")
    model: str = param(
        "", help="A calibrated model (a run's decoder.npz, or model.npz from 'errloop "
        "calibrate'): the session skips training and calibration and tests with it; it must "
        "match the amplifier's channels and rate. Empty: calibrate in the session")


@dataclass
class DecodingConfig:
    adaptation: str = param(
        "none", choices=("none", "supervised", "unsupervised", "both"),
        help="Online decoder updates in testing: none (the paper), supervised (route-learning "
             "labels), unsupervised (re-centring in target learning), both")
    forgetting: float = param(0.98, min=0.5, max=0.9999,
                              help="Forgetting factor per update (memory ~ 1/(1-λ) windows)")
    aggressiveness: float = param(1.0, min=0.0, max=10.0,
                                  help="Supervised: the largest change of a window's margin "
                                       "one passive-aggressive step makes (PA-I C, class-"
                                       "balanced)")
    latency_tracking_s: float = param(
        0.125, min=0.0, max=0.5,
        help="Supervised: also learn on windows up to this much later than the calibrated "
             "delay, in steps of two feature time steps (31 ms at 256 Hz), and decide with "
             "all offsets' weights, their scores weighted by their running losses (the "
             "ErrP's latency drifts in testing); 0 = off")


@dataclass
class TestingConfig:
    trials: int = param(600, min=0,
                        help="Robot steps in the testing phase; 0 = training only (no decoder)")
    route_trials: int = param(500, min=0, help="Of those, route learning with the target known")
    grid_radius: int = param(3, min=1, help="Diamond |x| + |y| <= radius")
    targets: str = param(
        "vertical", choices=("vertical", "horizontal"), help="Which pair of tips are the targets"
    )
    inter_move_s: float = param(2.5, min=0.1, help="Seconds between consecutive moves")


@dataclass
class LearningConfig:
    alpha: float = param(0.7, min=0.0, max=1.0, help="Learning rate of Eq. 2")
    gamma: float = param(0.5, min=0.0, max=1.0, help="Discount before the best route is found")
    gamma_after_best: float = param(0.9, min=0.0, max=1.0, help="Discount once it is found")
    epsilon: float = param(0.4, min=0.0, max=1.0, help="Exploration after the first iteration")
    epsilon_after_best: float = param(0.2, min=0.0, max=1.0, help="Exploration once best found")
    target_reward: float = param(100.0, help="Reward set on arrival at the target")
    errp_decay: float = param(0.9, min=0.0, max=1.0, help="r <- decay * r - 1 on an ErrP")
    epsilon_first: float = param(0.0, min=0.0, max=1.0,
                                 help="Exploration in a target's first iteration")
    epsilon_target_learning: float = param(0.0, min=0.0, max=1.0,
                                           help="Exploration of the route maps in target learning")
    gamma_target_learning: float = param(0.9, min=0.0, max=1.0,
                                         help="Discount of route updates in target learning")
    target_alpha: float = param(0.7, min=0.0, max=1.0, help="Learning rate of the target guess Qt")
    target_gamma: float = param(0.0, min=0.0, max=1.0, help="Discount of the target guess Qt")
    reward_before_update: bool = param(
        False, help="Set the +target_reward before that step's Q update (default: after it)")
    switch_reward_sign: str = param(
        "text", choices=("text", "listing"),
        help="Sign of the switch reward in target learning: the paper's text or its listing")
    use_errp: bool = param(True, help="false = the simple Q-learning baseline (ErrPs ignored)")
    tie_break: str = param(
        "random", choices=("random", "first"),
        help="Ties of the greedy choice: uniformly at random, or the first in the order "
        "right, left, up, down (MATLAB's max)")


@dataclass
class FeedbackConfig:
    vibration_s: float = param(1.0, min=0.0, max=5.0, help="Vibration length at command time")
    intensity: float = param(1.0, min=0.0, max=1.0, help="Vibration intensity")
    move_duration_s: float = param(1.0, min=0.1, max=2.4, help="Robot move time between cells")
    on_cuffs_lost: str = param(
        "pause", choices=("pause", "visual_only"),
        help="VT session whose cuffs' link is lost: pause until it returns, or go on with "
        "visual feedback only (marked in the recording)",
    )


@dataclass
class FaultsConfig:
    policy: str = param("pause", choices=("pause", "abort"),
                        help="On a device fault: stop the robot and pause, or abort the session")
    recovery: str = param("auto", choices=("auto", "operator"),
                          help="After a fault clears: resume by itself, or wait for the operator")
    max_pause_s: float = param(600.0, min=1.0, help="Abort when paused by a fault longer than this")


@dataclass
class RobotConfig:
    """Task space, motion limits and safety of the manipulator (UR5 base frame, metres)."""

    origin: list[float] = param(
        default_factory=lambda: [0.45, 0.0, 0.10],
        help="Tool position of grid cell (0, 0), robot base frame (x, y, z)",
    )
    x_axis: list[float] = param(
        default_factory=lambda: [0.0, 1.0, 0.0],
        help="Base-frame direction of grid +x ('right' as the person sees it)",
    )
    y_axis: list[float] = param(
        default_factory=lambda: [-1.0, 0.0, 0.0],
        help="Base-frame direction of grid +y ('up' as the person sees it)",
    )
    spacing: float = param(0.06, min=0.005, max=0.3, help="Distance between adjacent cells")
    tool_rotation: list[float] = param(
        default_factory=lambda: [3.141592653589793, 0.0, 0.0],
        help="Tool orientation at every cell (axis-angle, rad); default points down",
    )
    home_joints_deg: list[float] = param(
        default_factory=lambda: [180.0, -70.0, 115.0, -135.0, -90.0, 0.0],
        help="Preferred arm posture; each cell's IK solution is the one nearest to it",
    )
    max_joint_speed_deg_s: float = param(60.0, min=1.0, max=180.0, help="Joint speed limit")
    max_joint_acc_deg_s2: float = param(
        120.0, min=1.0, max=1500.0, help="Joint acceleration limit"
    )
    watchdog_s: float = param(
        0.25, min=0.02, max=5.0, help="Robot side stops when the control side is silent this long"
    )
    box_min: list[float] = param(
        default_factory=lambda: [0.15, -0.45, 0.02], help="Safety box lower corner (x, y, z)"
    )
    box_max: list[float] = param(
        default_factory=lambda: [0.75, 0.45, 0.60], help="Safety box upper corner (x, y, z)"
    )


@dataclass
class GuiConfig:
    """The session's web GUI (person's and operator's views)."""

    host: str = param("127.0.0.1", help="Address to serve on")
    allowed_hosts: list[str] = param(
        default_factory=list, help="Host names (besides loopback's) browsers may use to reach "
        "the GUI, e.g. the PC's LAN name; requests naming any other host are refused",
    )
    port: int = param(8765, min=0, max=65535, help="TCP port (0: any free port)")
    overlay: str = param(
        "", help="Grid-to-image homography (JSON from 'errloop calibrate-overlay'); empty: "
        "projected from the simulated camera, or a plain layout without a camera"
    )
    eeg_seconds: float = param(5.0, min=1.0, max=60.0, help="EEG shown in the operator's view")


@dataclass
class SessionConfig:
    session: SessionSection = field(default_factory=SessionSection)
    devices: DevicesConfig = field(default_factory=DevicesConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    testing: TestingConfig = field(default_factory=TestingConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    gui: GuiConfig = field(default_factory=GuiConfig)
    #: Where the config came from (not a TOML key).
    source: str = field(default="<defaults>", metadata={"internal": True})

    def to_dict(self) -> dict[str, Any]:
        """The config as plain TOML-ready data (for recordings and resumes)."""
        return {
            f.name: dataclasses.asdict(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if not f.metadata.get("internal")
        }


def config_fields() -> list[tuple[str, list[dataclasses.Field[Any]]]]:
    """Every ``(section name, its fields)`` of a config (the TOML tables), in order."""
    hints = typing.get_type_hints(SessionConfig)
    return [(f.name, list(dataclasses.fields(hints[f.name])))
            for f in dataclasses.fields(SessionConfig) if not f.metadata.get("internal")]


def to_toml(data: dict[str, Any]) -> str:
    """Config data (:meth:`SessionConfig.to_dict`) as TOML that :func:`parse_config` reads
    back to the same values (``inf`` and ``nan`` included)."""
    return tomli_w.dumps(data)


# ---------------------------------------------------------------------------- validation

_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*(?:\"([^\"]+)\"|'([^']+)'|([A-Za-z0-9_-]+))\s*=")


def _key_lines(text: str) -> dict[tuple[str, ...], int]:
    """(table..., key) -> 1-based line number, for error messages."""
    lines: dict[tuple[str, ...], int] = {}
    table: tuple[str, ...] = ()
    for number, line in enumerate(text.splitlines(), start=1):
        if m := _HEADER.match(line):
            table = tuple(part.strip().strip("\"'") for part in m.group(1).split("."))
            lines.setdefault(table, number)
        elif m := _KEY.match(line):
            key = m.group(1) or m.group(2) or m.group(3)
            lines.setdefault((*table, key), number)
    return lines


def _type_name(tp: Any) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _describe(value: Any) -> str:
    kind = {
        bool: "boolean",
        int: "integer",
        float: "number",
        str: "string",
        list: "list",
        dict: "table",
    }.get(type(value), type(value).__name__)
    return f"{kind} {value!r}"


def _check_scalar(value: Any, tp: Any) -> tuple[Any, str | None]:
    if tp is bool:
        ok = isinstance(value, bool)
        return value, None if ok else f"expected true or false, got {_describe(value)}"
    if tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        return value, None if ok else f"expected an integer, got {_describe(value)}"
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value), None
        return value, f"expected a number, got {_describe(value)}"
    if tp is str:
        ok = isinstance(value, str)
        return value, None if ok else f"expected a string, got {_describe(value)}"
    return value, f"unsupported field type {tp!r}"


def _convert(value: Any, tp: Any) -> tuple[Any, str | None]:
    origin = get_origin(tp)
    if origin is list:
        (item_tp,) = get_args(tp)
        if not isinstance(value, list):
            return value, f"expected a list of {_type_name(item_tp)}s, got {_describe(value)}"
        out = []
        for i, item in enumerate(value):
            converted, problem = _check_scalar(item, item_tp)
            if problem:
                return value, f"item {i}: {problem}"
            out.append(converted)
        return out, None
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _convert(value, args[0])
    return _check_scalar(value, tp)


def _check_range(value: Any, meta: dict[str, Any]) -> str | None:
    items = value if isinstance(value, list) else [value]
    for item in items:
        if meta.get("choices") is not None and item not in meta["choices"]:
            options = ", ".join(repr(c) for c in meta["choices"])
            return f"{item!r} is not one of {options}"
        if meta.get("min") is not None and isinstance(item, (int, float)) and item < meta["min"]:
            return f"{item!r} is below the minimum {meta['min']}"
        if meta.get("max") is not None and isinstance(item, (int, float)) and item > meta["max"]:
            return f"{item!r} is above the maximum {meta['max']}"
    return None


def _build_section(
    cls: type[T], data: dict[str, Any], path: tuple[str, ...], where: Any, problems: list[str]
) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = (
                f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(fields)}"
            )
            problems.append(
                f"{where(path + (key,))}unknown key {key!r} in [{'.'.join(path)}]{hint}"
            )
            continue
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                problems.append(f"{where(path + (key,))}[{key}] must be a table")
                continue
            kwargs[key] = _build_section(tp, value, path + (key,), where, problems)
            continue
        converted, problem = _convert(value, tp)
        problem = problem or _check_range(converted, fields[key].metadata)
        if problem:
            label = ".".join(path + (key,))
            problems.append(f"{where(path + (key,))}{label}: {problem}")
            continue
        kwargs[key] = converted
    return cls(**kwargs)


def parse_config(text: str, source: str = "<string>") -> SessionConfig:
    """Parse and validate TOML text; raises :class:`ConfigError` listing every problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{source}: not valid TOML: {exc}"]) from None
    lines = _key_lines(text)

    def where(path: tuple[str, ...]) -> str:
        line = lines.get(path) or lines.get(path[:-1])
        return f"{source}:{line}: " if line else f"{source}: "

    problems: list[str] = []
    top_fields = {
        f.name for f in dataclasses.fields(SessionConfig) if not f.metadata.get("internal")
    }
    for key, value in data.items():
        if key in top_fields and not isinstance(value, dict):
            problems.append(f"{where((key,))}{key!r} must be a table: [{key}]")
    sections = {k: v for k, v in data.items() if not (k in top_fields and not isinstance(v, dict))}
    config = _build_section(SessionConfig, sections, (), where, problems)
    problems.extend(_cross_checks(config, where))
    if problems:
        raise ConfigError(problems)
    config.source = source
    return config


def _cross_checks(config: SessionConfig, where: Any) -> list[str]:
    problems = []
    if config.training.grid_length % 2 == 0:
        problems.append(
            f"{where(('training', 'grid_length'))}training.grid_length: must be odd "
            f"(a centre cell to start from), got {config.training.grid_length}"
        )
    for o in config.training.orientations:
        if o not in ("horizontal", "vertical"):
            problems.append(
                f"{where(('training', 'orientations'))}training.orientations: {o!r} is not "
                "'horizontal' or 'vertical'"
            )
    if not config.training.orientations:
        problems.append(f"{where(('training', 'orientations'))}training.orientations: is empty")
    if 0 < config.testing.trials < config.testing.route_trials:
        problems.append(
            f"{where(('testing', 'route_trials'))}testing.route_trials: "
            f"{config.testing.route_trials} exceeds testing.trials = {config.testing.trials}"
        )
    if config.calibration.model and not config.testing.trials:
        problems.append(f"{where(('calibration', 'model'))}calibration.model: a session with a "
                        "model only tests, but testing.trials = 0")
    if not config.calibration.delays_s:
        problems.append(f"{where(('calibration', 'delays_s'))}calibration.delays_s: is empty")
    if config.feedback.move_duration_s >= config.training.inter_move_s:
        problems.append(
            f"{where(('feedback', 'move_duration_s'))}feedback.move_duration_s: "
            f"{config.feedback.move_duration_s} s does not fit between moves "
            f"(training.inter_move_s = {config.training.inter_move_s} s)"
        )
    problems.extend(_robot_checks(config, where))
    return problems


def _robot_checks(config: SessionConfig, where: Any) -> list[str]:
    """Every cell the session can visit must be reachable, away from singularities, in the box."""
    from errloop.core.robot.task_space import TaskSpace, TaskSpaceError, session_cells

    try:
        space = TaskSpace.from_config(config.robot)
        space.check(session_cells(config))
    except TaskSpaceError as exc:
        return [f"{where(('robot',))}robot: {exc}"]
    return []


def load_config(path: str | Path) -> SessionConfig:
    """Read and validate a session TOML file; an empty file is an error, not the defaults."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{p}: no such config file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{p}: cannot read: {exc}"]) from None
    if all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines()):
        raise ConfigError([f"{p}: the config file is empty (a session needs at least its "
                           "[devices] or [session]; see configs/sim.toml)"])
    return parse_config(text, source=str(p))
