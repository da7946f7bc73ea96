"""Loading and validating config/: vehicle parameters, controller settings, scenarios.

Every section is a frozen dataclass checked by hil_bench.schema: a bad file stops with one
line naming the file, the key and the problem (ConfigError, exit code 2).
"""

from __future__ import annotations

import dataclasses
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from hil_bench.events import Event, check_order
from hil_bench.expect import Expect
from hil_bench.link.faults import FaultConfig
from hil_bench.link.protocol import MODE_CODES
from hil_bench.paths import CONFIG_DIR, SCENARIO_DIR
from hil_bench.schema import ConfigError, build, check_value, p, pos

CONTROLLER_MODES = tuple(MODE_CODES)
MAX_DELAY = 6  # HIL_MAX_DELAY in firmware/core/hil_core.h
QP_MAX_BLOCKS = 8  # HIL_QP_MAX_BLOCKS
HORIZON_MODES = ("hmpc", "hmpc+tdc")  # the horizon MPC's modes


# --- vehicle.toml -------------------------------------------------------------------------


@dataclass(frozen=True)
class Body:
    M: float = pos(hi=10000.0)
    m: float = pos(hi=1000.0)
    l: float = pos(hi=10.0)  # noqa: E741 - the paper's symbol
    Ip: float = pos(hi=10000.0)
    Iw: float = pos(hi=100.0)
    r: float = pos(hi=5.0)
    g: float = pos(hi=100.0)


@dataclass(frozen=True)
class Friction:
    b_m: float = p(0.0, lo=0.0, hi=1000.0)
    b_w: float = p(0.0, lo=0.0, hi=1000.0)


@dataclass(frozen=True)
class Motor:
    type: str = p(choices=("series", "pm"))
    series_K: float = pos(hi=100.0)
    pm_Kt: float = pos(hi=100.0)
    pm_Ke: float = pos(hi=100.0)
    R: float = pos(hi=100.0)
    L: float = pos(hi=1.0)


@dataclass(frozen=True)
class Driver:
    v_bat: float = pos(hi=1000.0)
    i_max: float = pos(hi=10000.0)


@dataclass(frozen=True)
class Rider:
    lean_torque_nm: float = p(lo=0.0, hi=10000.0)


@dataclass(frozen=True)
class Sampling:
    rate_hz: float = p(lo=1.0, hi=2000.0)
    substeps: int = p(lo=1, hi=1000)


@dataclass(frozen=True)
class Gyro:
    lsb_per_dps: float = pos(hi=10000.0)
    noise_dps: float = p(lo=0.0, hi=100.0)
    bias_std_dps: float = p(lo=0.0, hi=100.0)


@dataclass(frozen=True)
class Accel:
    lsb_per_g: float = pos(hi=100000.0)
    noise_g: float = p(lo=0.0, hi=10.0)
    height_m: float = p(lo=-5.0, hi=5.0)


@dataclass(frozen=True)
class Encoder:
    cpr: int = p(lo=4, hi=1 << 24)


@dataclass(frozen=True)
class Sensors:
    gyro: Gyro
    accel: Accel
    encoder: Encoder


@dataclass(frozen=True)
class Limits:
    fall_pitch_deg: float = p(lo=1.0, hi=89.0)


@dataclass(frozen=True)
class Vehicle:
    body: Body
    friction: Friction
    motor: Motor
    driver: Driver
    rider: Rider
    sampling: Sampling
    sensors: Sensors
    limits: Limits


# --- controller.toml ----------------------------------------------------------------------


ESTIMATOR_KINDS = ("complementary", "kinematic")  # hil_bench.core.ESTIMATORS
CURRENT_KINDS = ("commanded", "observed")  # hil_bench.core.CURRENTS


@dataclass(frozen=True)
class Estimator:
    comp_tau_s: float = pos(hi=1000.0)
    speed_alpha: float = p(lo=0.0, hi=1.0, lo_open=True)
    # docs/controller.md: "complementary" compensates the accelerometer with the model's x'',
    # "kinematic" with the measured motion, its innovation gated
    kind: str = p("complementary", choices=ESTIMATOR_KINDS)
    gate_deg: float = p(5.0, lo=0.0, hi=89.0, lo_open=True)  # kinematic: innovation gate
    innovation_alpha: float = p(0.1, lo=0.0, hi=1.0, lo_open=True)  # kinematic: its low-pass
    recover_s: float = p(1.0, lo=0.0, hi=600.0)  # kinematic: outside the gate before let in


@dataclass(frozen=True)
class Lower:
    """The lower layer: which current the voltage (eq. 30) starts from."""

    current: str = p("commanded", choices=CURRENT_KINDS)
    # observed: share of the torque error the measured motion shows corrected a sample
    observer_gain: float = p(0.3, lo=0.0, hi=1.0)


@dataclass(frozen=True)
class MpcGains:
    k_pitch: float = p(lo=-1e6, hi=1e6)
    k_rate: float = p(lo=-1e6, hi=1e6)
    k_speed: float = p(lo=-1e6, hi=1e6)

    def check(self, where: str) -> None:
        if self.k_pitch == self.k_rate == self.k_speed == 0.0:
            raise ConfigError(f"{where}: k_pitch, k_rate and k_speed are all 0: the MPC "
                              "would ask for no torque")


@dataclass(frozen=True)
class Tdc:
    gain: float = p(lo=0.0, hi=1.0)
    alpha: float = p(lo=0.0, hi=1.0, lo_open=True)
    h_max: float = pos(hi=1e6)


@dataclass(frozen=True)
class Safety:
    tilt_cutoff_deg: float = p(lo=1.0, hi=90.0)


@dataclass(frozen=True)
class Hmpc:
    """The horizon MPC (modes hmpc, hmpc+tdc): its QP is designed from these by
    hil_bench.hmpc (docs/controller.md)."""

    horizon: int = p(lo=1, hi=200)  # samples
    blocks: tuple[int, ...] = p(lo=1, hi=200)  # samples per input block
    iterations: int = p(lo=1, hi=255)  # fast-gradient iterations a step (0: no torque)
    # LQR weights (Bryson's rule: the size accepted for each); the [mpc] gains' design too
    pitch_deg: float = pos(hi=90.0)
    rate: float = pos(hi=100.0)  # rad/s
    speed: float = pos(hi=100.0)  # m/s
    accel: float = pos(hi=1e4)  # rad/s^2

    def check(self, where: str) -> None:
        if not 1 <= len(self.blocks) <= QP_MAX_BLOCKS:
            raise ConfigError(f"{where}: blocks = {list(self.blocks)}: 1 to {QP_MAX_BLOCKS} "
                              "blocks")
        if sum(self.blocks) != self.horizon:
            raise ConfigError(f"{where}: blocks = {list(self.blocks)} sum to "
                              f"{sum(self.blocks)}, not the horizon {self.horizon}")


@dataclass(frozen=True)
class ControllerSettings:
    estimator: Estimator
    mpc: MpcGains
    tdc: Tdc
    safety: Safety
    hmpc: Hmpc
    lower: Lower = field(default_factory=Lower)


# --- scenarios/*.toml ---------------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioController:
    mode: str = p("mpc+tdc", choices=CONTROLLER_MODES)
    # delay the predictor assumes; -1: 0 (the paper's) for mpc, the plant's for hmpc
    predict_delay: int = p(-1, lo=-1, hi=MAX_DELAY)
    tdc_delay: int = p(-1, lo=-1, hi=MAX_DELAY)  # delay TDC aligns to; -1: the plant's


@dataclass(frozen=True)
class Initial:
    pitch_deg: float = p(0.0, lo=-89.0, hi=89.0)
    rate_dps: float = p(0.0, lo=-1000.0, hi=1000.0)


@dataclass(frozen=True)
class Lean:
    kind: str = p("none", choices=("none", "eq32", "step"))
    step_rad: float = p(0.0, lo=-1.6, hi=1.6)
    step_time_s: float = p(1.0, lo=0.0, hi=1e6)


@dataclass(frozen=True)
class Push:
    force_n: float = p(0.0, lo=-1e5, hi=1e5)  # horizontal, at the body's COG
    time_s: float = p(1.0, lo=0.0, hi=1e6)
    duration_s: float = p(0.1, lo=0.0, hi=1e3)


@dataclass(frozen=True)
class Mismatch:
    """Plant parameters as factors of the controller's nominal model."""

    mass: float = p(1.0, lo=0.1, hi=10.0)
    pitch_inertia: float = p(1.0, lo=0.1, hi=10.0)
    cog_height: float = p(1.0, lo=0.1, hi=10.0)


@dataclass(frozen=True)
class Scenario:
    # Tables of a scenario file that load_run reads (and takes out) before building it.
    READ_APART: ClassVar[tuple[str, ...]] = ("faults", "set")

    name: str = p("")  # the run's name; "" means the file's name
    description: str = p("")
    duration_s: float = p(10.0, lo=0.0, hi=1e6, lo_open=True)
    seed: int = p(0, lo=0, hi=2**32 - 1)
    delay: int = p(0, lo=0, hi=MAX_DELAY)  # plant motor response delay [samples]
    vehicle: str = p("vehicle.toml")  # relative to config/
    controller_settings: str = p("controller.toml")  # relative to config/
    controller: ScenarioController = field(default_factory=ScenarioController)
    initial: Initial = field(default_factory=Initial)
    lean: Lean = field(default_factory=Lean)
    push: Push = field(default_factory=Push)
    mismatch: Mismatch = field(default_factory=Mismatch)
    events: tuple[Event, ...] = ()  # [[events]]: hil_bench.events
    expect: Expect = field(default_factory=Expect)  # [expect]: hil_bench.expect

    @property
    def link_events(self) -> bool:
        """Whether an event is a link event (HIL runs in real time)."""
        return any(e.link is not None for e in self.events)

    def check(self, where: str) -> None:
        check_order(self.events, where)
        if self.expect.failsafe_within_ms is not None and not self.link_events:
            raise ConfigError(f"{where}: expect.failsafe_within_ms needs a link event "
                              "([[events]] with link = {...})")
        if self.expect.recovered_within_s is not None and not self.events:
            raise ConfigError(f"{where}: expect.recovered_within_s needs an event to recover "
                              "from ([[events]])")


def read_toml(path: Path, named_by: str = "") -> dict[str, Any]:
    """A config file's table. Only a regular file is read (a FIFO or /dev/zero would block
    or never end); ``named_by`` says where its name came from (a scenario's key), for the
    one line of an error. Every config file hil-bench reads comes through here."""
    where = f"{named_by}{path}"
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO's open would wait for a writer
    except FileNotFoundError:
        raise ConfigError(f"{where}: file not found") from None
    except OSError as e:
        raise ConfigError(f"{where}: cannot read it: {e.strerror}") from None
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise ConfigError(f"{where}: is a directory, not a TOML file")
        if not stat.S_ISREG(mode):
            raise ConfigError(f"{where}: not a regular file ({_file_kind(mode)}), not a "
                              "TOML file")
        try:
            return tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: not valid TOML: {e}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{where}: not valid TOML: not UTF-8 text") from None
        except OSError as e:
            raise ConfigError(f"{where}: cannot read it: {e.strerror}") from None


def _file_kind(mode: int) -> str:
    kinds = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
    return next((name for test, name in kinds if test(mode)), "not a file")


def load_file(cls: type, path: Path, named_by: str = "") -> Any:
    return build(cls, read_toml(path, named_by), str(path))


# --- what a run needs ---------------------------------------------------------------------


@dataclass(frozen=True)
class RunConfig:
    """A scenario resolved with its vehicle and controller settings (and CLI overrides)."""

    name: str
    scenario: Scenario
    vehicle: Vehicle
    controller: ControllerSettings
    source: Path
    faults: FaultConfig | None = None  # the scenario's [faults] table (HIL runs)

    @property
    def tdc_delay(self) -> int:
        d = self.scenario.controller.tdc_delay
        return self.scenario.delay if d < 0 else d

    @property
    def predict_delay(self) -> int:
        d = self.scenario.controller.predict_delay
        if d >= 0:
            return d
        return self.scenario.delay if self.scenario.controller.mode in HORIZON_MODES else 0

    @property
    def steps(self) -> int:
        return int(round(self.scenario.duration_s * self.vehicle.sampling.rate_hz))


def scenario_path(name_or_path: str) -> Path:
    """A scenario name from config/scenarios/, or a path to a TOML file."""
    cand = Path(name_or_path)
    if cand.suffix == ".toml" or cand.exists() or "/" in name_or_path:
        return cand
    path = SCENARIO_DIR / f"{name_or_path}.toml"
    if not path.exists():
        known = ", ".join(list_scenarios())
        raise ConfigError(f"unknown scenario '{name_or_path}' (known: {known})")
    return path


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_run(
    name_or_path: str,
    *,
    controller: str | None = None,
    delay: int | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    predict_delay: int | None = None,
    events: list[dict[str, Any]] | None = None,
    expect: dict[str, Any] | None = None,
) -> RunConfig:
    """Load a scenario and what it refers to, set its [set] values, then apply command-line
    overrides. ``events`` and ``expect`` (as the TOML tables: a list of event tables, the
    [expect] table) replace the scenario's."""
    path = scenario_path(name_or_path)
    raw = read_toml(path)
    apart = {key: raw.pop(key, None) for key in Scenario.READ_APART}
    faults = _faults(apart["faults"], path)
    values = set_values(apart["set"], path)
    sc: Scenario = build(Scenario, raw, str(path))
    vehicle = load_file(Vehicle, _relative(path, sc.vehicle), _named(path, "vehicle"))
    settings = load_file(ControllerSettings, _relative(path, sc.controller_settings),
                         _named(path, "controller_settings"))
    cfg = RunConfig(sc.name or path.stem, sc, vehicle, settings, path, faults)
    if values:  # before the command line's overrides, which win
        cfg = apply_values(cfg, values, f"{path} [set]")
    sc = _overridden(cfg.scenario, controller, delay, duration_s, seed, predict_delay)
    if events is not None or expect is not None:
        sc = _replace_tables(sc, events, expect)
    return dataclasses.replace(cfg, scenario=sc, name=sc.name or path.stem)


def _overridden(sc: Scenario, controller: str | None, delay: int | None,
                duration_s: float | None, seed: int | None,
                predict_delay: int | None) -> Scenario:
    """The scenario with the command line's values, each checked and named as its option."""
    overrides: dict[str, Any] = {}
    ctl: dict[str, Any] = {}
    where = "command line"
    if controller is not None:
        ctl["mode"] = check_value(
            controller, str, {"choices": CONTROLLER_MODES}, f"{where}: --controller"
        )
    if predict_delay is not None:
        meta = {"lo": 0, "hi": MAX_DELAY}
        ctl["predict_delay"] = check_value(predict_delay, int, meta, f"{where}: --predict-delay")
    if delay is not None:
        overrides["delay"] = check_value(
            delay, int, {"lo": 0, "hi": MAX_DELAY}, f"{where}: --delay"
        )
    if duration_s is not None:
        meta = {"lo": 0.0, "hi": 1e6, "lo_open": True}
        overrides["duration_s"] = check_value(duration_s, float, meta, f"{where}: --duration")
    if seed is not None:
        overrides["seed"] = check_value(seed, int, {"lo": 0, "hi": 2**32 - 1}, f"{where}: --seed")
    if ctl:
        overrides["controller"] = dataclasses.replace(sc.controller, **ctl)
    return dataclasses.replace(sc, **overrides)


def _replace_tables(sc: Scenario, events: Any, expect: Any) -> Scenario:
    """The scenario with the events and expectations given as arguments, checked as in a
    file (the errors name the argument)."""
    table = dataclasses.asdict(sc)
    if events is not None:
        table["events"] = events
    if expect is not None:
        table["expect"] = expect
    where = "arguments" if events is not None and expect is not None else (
        "events argument" if events is not None else "expect argument")
    return build(Scenario, table, where)


def _faults(table: Any, path: Path) -> FaultConfig | None:
    """A scenario's [faults] table: link fault injection, as --faults gives it."""
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: 'faults' must be a table, got {table!r}")
    try:
        return FaultConfig.from_dict(table)
    except ValueError as e:
        raise ConfigError(f"{path}: {e}") from None


FILE_KEYS = ("vehicle", "controller_settings")  # a scenario's file names: not for [set]


def set_values(table: Any, path: Path) -> dict[str, Any]:
    """A scenario's [set] table as dotted keys (``"mpc.k_pitch" = 160.0``, or the same
    written as nested tables) for ``apply_values``: values of the files it uses, set for
    this scenario only, so each parameter keeps its one home."""
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: 'set' must be a table of dotted keys, got {table!r}")
    values = _flatten(table)
    for key in values:
        if key in FILE_KEYS:
            raise ConfigError(f"{path} [set]: '{key}' names a file: give it at the top "
                              "level, not in [set]")
    return values


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _named(scenario_file: Path, key: str) -> str:
    """The start of an error about the file a scenario's ``key`` names."""
    return f"{scenario_file}: key '{key}' names "


def _relative(scenario_file: Path, ref: str) -> Path:
    """Files a scenario names are looked up in config/, or beside the scenario file."""
    ref_path = Path(ref)
    if ref_path.is_absolute():
        return ref_path
    beside = scenario_file.parent / ref_path
    return beside if beside.exists() else CONFIG_DIR / ref_path


def to_dict(obj: Any) -> dict[str, Any]:
    return dataclasses.asdict(obj)


# --- values set by dotted key (a sweep's grid) --------------------------------------------

# Short names for the scenario's most swept keys.
SHORT_KEYS = {"controller": "controller.mode", "predict_delay": "controller.predict_delay",
              "tdc_delay": "controller.tdc_delay"}
_SECTIONS = (("scenario", Scenario), ("controller_settings", ControllerSettings),
             ("vehicle", Vehicle))


def section_of(key: str) -> tuple[str, str]:
    """Which file a dotted key belongs to and the key within it: "vehicle." or
    "controller_settings." says so; else the first of scenario, controller settings and
    vehicle whose top-level key or table it names."""
    key = SHORT_KEYS.get(key, key)
    head, _, rest = key.partition(".")
    if head in ("vehicle", "controller_settings") and rest:
        return head, rest
    for name, cls in _SECTIONS:
        if head in {f.name for f in dataclasses.fields(cls)}:
            return name, key
    raise ConfigError(f"unknown key '{key}' (not a key of the scenario, controller.toml or "
                      "vehicle.toml)")


def _walk(table: Any, parts: list[str]) -> Any:
    """The table (or array) at ``parts`` below ``table``; a number indexes an array of
    tables (``events.0.fault.value_dps``). None when there is none."""
    for part in parts:
        if isinstance(table, tuple | list) and part.isdigit() and int(part) < len(table):
            table = table[int(part)]
        elif isinstance(table, dict) and isinstance(table.get(part), dict | tuple | list):
            table = table[part]
        else:
            return None
    return table


def _settable(table: Any, last: str) -> bool:
    if not isinstance(table, dict):
        return False  # an array's element is a whole table, not a value
    return last in table and not isinstance(table[last], dict | tuple | list)


def apply_values(cfg: RunConfig, values: dict[str, Any], where: str) -> RunConfig:
    """``cfg`` with each dotted key of ``values`` set, checked exactly as in a file (a bad
    key or value is a ConfigError naming ``where`` and the key). An event's value is set by
    its index: ``events.1.fault.value_dps``."""
    tables = {"scenario": dataclasses.asdict(cfg.scenario),
              "controller_settings": dataclasses.asdict(cfg.controller),
              "vehicle": dataclasses.asdict(cfg.vehicle)}
    for key, value in values.items():
        try:
            section, path = section_of(key)
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
        *parents, last = path.split(".")
        table = _walk(tables[section], parents)
        if table is None or not _settable(table, last):
            raise ConfigError(f"{where}: unknown key '{key}' (not a value of {section})")
        table[last] = value
    return dataclasses.replace(
        cfg, scenario=build(Scenario, tables["scenario"], where),
        controller=build(ControllerSettings, tables["controller_settings"], where),
        vehicle=build(Vehicle, tables["vehicle"], where))
