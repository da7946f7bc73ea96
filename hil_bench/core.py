"""The controller core (firmware/core/, C) loaded from its host build with ctypes.

There is no Python copy of the controller: SIL runs call the same C code the firmware runs.
The ctypes structs mirror firmware/core/hil_core.h; ``Core`` checks the sizes against the
library's own (hil_core_abi) so a layout drift fails loudly instead of corrupting memory.
"""

from __future__ import annotations

import ctypes as C
import math
import os
import subprocess
from pathlib import Path

from hil_bench.config import RunConfig
from hil_bench.errors import UserError
from hil_bench.plant.plant import motor_params
from hil_bench.plant.sensors import SensorFrame

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE_DIR = ROOT / "firmware"
HOST_LIB = FIRMWARE_DIR / "build" / "host" / "libhilcore.so"
MODES = {"none": 0, "mpc": 1, "mpc+tdc": 2}

FLAG_BALANCING = 0x01
FLAG_SATURATED = 0x02
FLAG_TILT_CUTOFF = 0x04
FLAG_FAILSAFE = 0x08


class Params(C.Structure):
    _fields_ = [
        (name, C.c_float)
        for name in [
            "M",
            "m",
            "l",
            "Ip",
            "Iw",
            "r",
            "g",
            "b_m",
            "b_w",
            "K",
            "Ke",
            "R",
            "L",
            "v_bat",
            "i_max",
            "T",
            "gyro_lsb_per_dps",
            "acc_lsb_per_g",
            "acc_height",
            "enc_cpr",
            "comp_tau",
            "speed_alpha",
            "k_pitch",
            "k_rate",
            "k_speed",
            "tdc_gain",
            "tdc_alpha",
            "h_max",
            "tilt_cutoff",
        ]
    ] + [(name, C.c_uint8) for name in ("mode", "motor_type", "predict_delay", "tdc_delay")]


class Sensor(C.Structure):
    _fields_ = [
        ("gyro", C.c_int16),
        ("acc_x", C.c_int16),
        ("acc_z", C.c_int16),
        ("pad", C.c_int16),
        ("enc_l", C.c_int32),
        ("enc_r", C.c_int32),
    ]


OUTPUT_FLOATS = [
    "pitch",
    "pitch_rate",
    "speed",
    "pred_pitch",
    "pred_rate",
    "pred_speed",
    "accel_des",
    "tau_mpc",
    "h_hat",
    "tau_cmd",
    "i_cmd",
    "v_cmd",
]


class Output(C.Structure):
    _fields_ = [("duty", C.c_int16 * 2), ("flags", C.c_uint8), ("pad", C.c_uint8 * 3)] + [
        (name, C.c_float) for name in OUTPUT_FLOATS
    ]


class Abi(C.Structure):
    _fields_ = [(n, C.c_uint16) for n in ("params", "sensor", "output", "ctrl")]


def params_for_run(run: RunConfig) -> Params:
    """The controller's parameters: the vehicle's nominal values (no scenario mismatch),
    the controller settings and the scenario's controller choices."""
    v, cs, sc = run.vehicle, run.controller, run.scenario
    b, mot = v.body, motor_params(run)
    return Params(
        M=b.M, m=b.m, l=b.l, Ip=b.Ip, Iw=b.Iw, r=b.r, g=b.g,
        b_m=v.friction.b_m, b_w=v.friction.b_w,
        K=mot.K, Ke=mot.Ke, R=mot.R, L=mot.L, v_bat=mot.v_bat, i_max=mot.i_max,
        T=1.0 / v.sampling.rate_hz,
        gyro_lsb_per_dps=v.sensors.gyro.lsb_per_dps,
        acc_lsb_per_g=v.sensors.accel.lsb_per_g,
        acc_height=v.sensors.accel.height_m,
        enc_cpr=float(v.sensors.encoder.cpr),
        comp_tau=cs.estimator.comp_tau_s,
        speed_alpha=cs.estimator.speed_alpha,
        k_pitch=cs.mpc.k_pitch, k_rate=cs.mpc.k_rate, k_speed=cs.mpc.k_speed,
        tdc_gain=cs.tdc.gain, tdc_alpha=cs.tdc.alpha, h_max=cs.tdc.h_max,
        tilt_cutoff=math.radians(cs.safety.tilt_cutoff_deg),
        mode=MODES[sc.controller.mode],
        motor_type=0 if mot.series else 1,
        predict_delay=sc.controller.predict_delay,
        tdc_delay=run.tdc_delay,
    )  # fmt: skip


def params_hash(params: Params) -> int:
    """FNV-1a 32 over the struct's bytes, as hil_params_hash() in the core computes it."""
    h = 2166136261
    for byte in bytes(params):
        h = ((h ^ byte) * 16777619) & 0xFFFFFFFF
    return h


def make_failure(res: subprocess.CompletedProcess[str]) -> str:
    """The line of a failed make that says why: the compiler's first error, which says more
    than make's closing "Error 1"; else the last line of output."""
    lines = (res.stderr.strip() or res.stdout.strip() or "(no output)").splitlines()
    errors = [ln.strip() for ln in lines if "error" in ln and not ln.startswith("make")]
    return errors[0] if errors else lines[-1]


def build_host_lib() -> Path:
    """Build the host library if its sources changed (make decides); return its path."""
    override = os.environ.get("HIL_BENCH_CORE_LIB")
    if override:
        return Path(override)
    try:
        res = subprocess.run(
            ["make", "-s", "-C", str(FIRMWARE_DIR), "host"], capture_output=True, text=True
        )
    except FileNotFoundError:
        raise UserError(
            "cannot build the controller core: 'make' not found (run make setup)"
        ) from None
    if res.returncode != 0:
        raise UserError(f"building the controller core failed: {make_failure(res)}")
    return HOST_LIB


_lib_cache: dict[Path | None, C.CDLL] = {}


def load_lib(path: Path | None = None) -> C.CDLL:
    """The library at ``path``, or the host build (built once per process if needed)."""
    if path is None:
        if None in _lib_cache:
            return _lib_cache[None]
        _lib_cache[None] = load_lib(build_host_lib())
        return _lib_cache[None]
    if path not in _lib_cache:
        lib = C.CDLL(str(path))
        lib.hil_ctrl_init.argtypes = [C.c_void_p, C.POINTER(Params)]
        lib.hil_ctrl_reset.argtypes = [C.c_void_p]
        lib.hil_ctrl_step.argtypes = [C.c_void_p, C.POINTER(Sensor), C.POINTER(Output)]
        lib.hil_model_affine.argtypes = [C.POINTER(Params), C.POINTER(C.c_float)] + [
            C.POINTER(C.c_float)
        ] * 4
        lib.hil_core_abi.argtypes = [C.POINTER(Abi)]
        lib.hil_params_hash.argtypes = [C.POINTER(Params)]
        lib.hil_params_hash.restype = C.c_uint32
        abi = Abi()
        lib.hil_core_abi(C.byref(abi))
        mine = (C.sizeof(Params), C.sizeof(Sensor), C.sizeof(Output))
        if (abi.params, abi.sensor, abi.output) != mine:
            raise RuntimeError(
                f"{path}: struct sizes {abi.params, abi.sensor, abi.output} "
                f"differ from hil_bench.core's {mine}: rebuild or update core.py"
            )
        _lib_cache[path] = lib
    return _lib_cache[path]


class Core:
    """One controller instance of the host build."""

    def __init__(self, params: Params, lib: C.CDLL | None = None) -> None:
        self.lib = lib or load_lib()
        abi = Abi()
        self.lib.hil_core_abi(C.byref(abi))
        self.params = params  # kept alive: the C state points at it
        self._state = C.create_string_buffer(abi.ctrl)
        self._sensor = Sensor()
        self.out = Output()
        self.lib.hil_ctrl_init(self._state, C.byref(self.params))
        self._step = self.lib.hil_ctrl_step
        self._sp, self._op = C.byref(self._sensor), C.byref(self.out)

    def reset(self) -> None:
        self.lib.hil_ctrl_reset(self._state)

    def step(self, s: SensorFrame) -> Output:
        sensor = self._sensor
        sensor.gyro, sensor.acc_x, sensor.acc_z = s.gyro, s.acc_x, s.acc_z
        sensor.enc_l, sensor.enc_r = s.enc_l, s.enc_r
        self._step(self._state, self._sp, self._op)
        return self.out

    def model_affine(self, state: tuple[float, float, float, float]) -> tuple[float, ...]:
        """The controller's model: (fx, bx, f, b) with x'' = fx + bx tau, theta'' = f + b tau."""
        s = (C.c_float * 4)(*state)
        outs = [C.c_float() for _ in range(4)]
        self.lib.hil_model_affine(C.byref(self.params), s, *[C.byref(o) for o in outs])
        return tuple(o.value for o in outs)
