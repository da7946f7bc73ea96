"""The controller core (firmware/core/, C) loaded from its host build with ctypes.

There is no Python copy of the controller: SIL runs call the same C code the firmware runs.
The ctypes structs mirror firmware/core/hil_core.h; loading the library compares every
field's name, offset and size and every shared constant with the compiled core's own
(hil_layout.c), so a layout drift fails loudly instead of feeding the controller wrong
values. A run's parameters are assembled from config/ by hil_bench.params.
"""

from __future__ import annotations

import ctypes as C
import itertools
import math
from pathlib import Path

from hil_bench.build import build_host_lib
from hil_bench.config import MAX_DELAY, QP_MAX_BLOCKS
from hil_bench.link.protocol import DUTY_FULL_SCALE, MODE_CODES, Flag
from hil_bench.plant.sensors import SensorFrame

MODES = MODE_CODES  # HIL_MODE_*
MOTOR_SERIES, MOTOR_PM = 0, 1  # HIL_MOTOR_*
ESTIMATORS = {"complementary": 0, "kinematic": 1}  # HIL_EST_*
CURRENTS = {"commanded": 0, "observed": 1}  # HIL_CURRENT_*
# HIL_STAGE_*: the stages of a control step, in the order it runs them, as the firmware
# marks them for the cycle profile (docs/firmware.md); 0 ends the step.
STAGES = {"end": 0, "tdc": 1, "estimator": 2, "predictor": 3, "upper": 4, "motor": 5,
          "output": 6, "qp": 7, "fgm": 8}
HMPC_STAGES = ("qp", "fgm")  # only the hmpc modes run these
QP_ONE = 4096  # HIL_QP_ONE: the QP's iterates are Q12
# HIL_Q_*: the fixed-point formats of the step's quantities (a value is int32 / 2^Q).
Q_FORMATS = {"ANGLE": 28, "RATE": 24, "ACCEL": 20, "TORQUE": 16, "CURRENT": 16, "VOLTAGE": 16}
# HIL_QP_Q_*: the QP's interface in the step's formats, and its gradient's Q
QP_Q_PITCH, QP_Q_SPEED, QP_Q_TORQUE = Q_FORMATS["ANGLE"], Q_FORMATS["RATE"], Q_FORMATS["TORQUE"]
QP_Q_GRAD = 21


class Qp(C.Structure):
    """hil_qp_t: the horizon MPC's condensed QP (hil_bench.hmpc designs it,
    hil_bench.params fills it in)."""

    _fields_ = [
        ("m", (C.c_int16 * QP_MAX_BLOCKS) * QP_MAX_BLOCKS),
        ("g", (C.c_int16 * 4) * QP_MAX_BLOCKS),
        ("shift", C.c_int8 * 4),
        ("u_scale", C.c_float),
        ("beta", C.c_int16),
        ("blocks", C.c_uint8),
        ("iterations", C.c_uint8),
        ("next", C.c_uint8 * QP_MAX_BLOCKS),
        ("a", C.c_int32),
        ("k_hi", C.c_int16),
        ("k_lo", C.c_int16),
        ("u_q", C.c_int16),
        ("u_shift", C.c_uint8),
        ("k_sh", C.c_uint8),
        ("series", C.c_uint8),
        ("pad", C.c_uint8 * 3),
    ]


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
            "est_gate",
            "innov_alpha",
            "obs_gain",
            "k_pitch",
            "k_rate",
            "k_speed",
            "tdc_gain",
            "tdc_alpha",
            "h_max",
            "tilt_cutoff",
        ]
    ] + [("qp", Qp), ("est_recover", C.c_uint16)] + [
        (name, C.c_uint8) for name in ("mode", "motor_type", "predict_delay", "tdc_delay",
                                       "est_kind", "current_kind")
    ]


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
    "i_obs",
]


I_OBS_OFF = -(2**31)  # HIL_I_OBS_OFF: hil_output_t.i_obs with the observer off


class OutputQ(C.Structure):
    """hil_output_t: the step's result in fixed point (HIL_Q_* formats)."""

    _fields_ = [("duty", C.c_int16 * 2), ("flags", C.c_uint8), ("pad", C.c_uint8 * 3)] + [
        (name, C.c_int32) for name in OUTPUT_FLOATS
    ]


class Output(C.Structure):
    """hil_diag_t: the same in SI units (hil_output_diag), as SIL runs record it."""

    _fields_ = [("duty", C.c_int16 * 2), ("flags", C.c_uint8), ("pad", C.c_uint8 * 3)] + [
        (name, C.c_float) for name in OUTPUT_FLOATS
    ]


class Abi(C.Structure):
    _fields_ = [(n, C.c_uint16) for n in ("params", "sensor", "output", "ctrl")]


class Field(C.Structure):
    _fields_ = [("name", C.c_char_p), ("offset", C.c_uint16), ("size", C.c_uint16)]


class Const(C.Structure):
    _fields_ = [("name", C.c_char_p), ("value", C.c_int32)]


# The structs the core describes (HIL_STRUCT_*) and the constants Python shares with it.
MIRRORS: dict[int, type[C.Structure]] = {0: Params, 1: Sensor, 2: OutputQ, 3: Qp, 4: Output}
CONSTANTS = {
    "HIL_MAX_DELAY": MAX_DELAY,
    "HIL_QP_MAX_BLOCKS": QP_MAX_BLOCKS,
    "HIL_QP_ONE": QP_ONE,
    "HIL_QP_Q_PITCH": QP_Q_PITCH,
    "HIL_QP_Q_SPEED": QP_Q_SPEED,
    "HIL_QP_Q_TORQUE": QP_Q_TORQUE,
    "HIL_QP_Q_GRAD": QP_Q_GRAD,
    **{f"HIL_MODE_{k.upper().replace('+', '_')}": v for k, v in MODES.items()},
    "HIL_MOTOR_SERIES": MOTOR_SERIES,
    "HIL_MOTOR_PM": MOTOR_PM,
    "HIL_DUTY_FULL_SCALE": DUTY_FULL_SCALE,
    **{f"HIL_EST_{k.upper()}": v for k, v in ESTIMATORS.items()},
    **{f"HIL_CURRENT_{k.upper()}": v for k, v in CURRENTS.items()},
    **{f"HIL_FLAG_{f.name}": int(f) for f in Flag},
    **{f"HIL_STAGE_{k.upper()}": v for k, v in STAGES.items()},
    **{f"HIL_Q_{k}": v for k, v in Q_FORMATS.items()},
    "HIL_I_OBS_OFF": I_OBS_OFF,
}


def c_fields(lib: C.CDLL, which: int) -> list[tuple[str, int, int]]:
    """(name, offset, size) of each field of struct ``which`` as the library was compiled."""
    n = C.c_uint8()
    table = lib.hil_core_fields(which, C.byref(n))
    return [(table[i].name.decode(), table[i].offset, table[i].size) for i in range(n.value)]


def py_fields(cls: type[C.Structure]) -> list[tuple[str, int, int]]:
    """The same for a ctypes mirror."""
    return [(name, getattr(cls, name).offset, getattr(cls, name).size) for name, _ in cls._fields_]


def check_layout(lib: C.CDLL, path: Path | str,
                 mirrors: dict[int, type[C.Structure]] = MIRRORS,
                 constants: dict[str, int] = CONSTANTS) -> None:
    """Every mirrored field and shared constant must equal the compiled core's."""
    for which, cls in mirrors.items():
        ours, theirs = py_fields(cls), c_fields(lib, which)
        for a, b in itertools.zip_longest(ours, theirs):
            if a != b:
                raise RuntimeError(f"{path}: {cls.__name__} field {a} differs from the core's "
                                   f"{b} (name, offset, size): update hil_bench/core.py")
    n = C.c_uint8()
    table = lib.hil_core_constants(C.byref(n))
    theirs_c = {table[i].name.decode(): table[i].value for i in range(n.value)}
    if theirs_c != constants:
        bad = sorted(set(theirs_c.items()) ^ set(constants.items()))
        raise RuntimeError(f"{path}: constants differ from the core's: {bad[0]}")


_lib_cache: dict[Path | None, C.CDLL] = {}


def load_lib(path: Path | None = None) -> C.CDLL:
    """The library at ``path``, or the host build (built once per process if needed)."""
    if path is None:
        if None not in _lib_cache:
            _lib_cache[None] = load_lib(build_host_lib())
        return _lib_cache[None]
    if path not in _lib_cache:
        lib = C.CDLL(str(path))
        lib.hil_ctrl_init.argtypes = [C.c_void_p, C.POINTER(Params)]
        lib.hil_ctrl_reset.argtypes = [C.c_void_p]
        lib.hil_ctrl_step.argtypes = [C.c_void_p, C.POINTER(Sensor), C.POINTER(OutputQ)]
        lib.hil_ctrl_step_diag.argtypes = [C.c_void_p, C.POINTER(Sensor), C.POINTER(Output)]
        lib.hil_ctrl_step_batch.argtypes = [C.c_void_p, C.POINTER(Sensor), C.POINTER(Output),
                                            C.c_uint16]
        lib.hil_ref_init.argtypes = [C.c_void_p, C.POINTER(Params)]
        lib.hil_ref_reset.argtypes = [C.c_void_p]
        lib.hil_ref_step.argtypes = [C.c_void_p, C.POINTER(Sensor), C.POINTER(Output)]
        lib.hil_ref_size.restype = C.c_uint16
        lib.hil_fxk_init.argtypes = [C.c_void_p, C.POINTER(Params)]
        lib.hil_fxk_size.restype = C.c_uint16
        lib.hil_model_affine.argtypes = [C.POINTER(Params), C.POINTER(C.c_float)] + [
            C.POINTER(C.c_float)
        ] * 4
        lib.hil_core_abi.argtypes = [C.POINTER(Abi)]
        lib.hil_model_linear.argtypes = [C.POINTER(Params), C.POINTER(C.c_float * 3 * 3),
                                         C.POINTER(C.c_float * 3)]
        plan = C.POINTER(C.c_int16 * QP_MAX_BLOCKS)
        lib.hil_qp_box.argtypes = [C.POINTER(Qp), C.c_int32, C.POINTER(C.c_int16),
                                   C.POINTER(C.c_int16)]
        lib.hil_qp_warm_start.argtypes = [C.POINTER(Qp), plan]
        lib.hil_qp_solve.argtypes = [C.POINTER(Qp), C.POINTER(C.c_int32 * 3), C.c_int32,
                                     C.c_int16, C.c_int16, C.c_uint8, plan]
        lib.hil_qp_torque.argtypes = [C.POINTER(Qp), plan]
        lib.hil_qp_torque.restype = C.c_int32
        lib.hil_params_hash.argtypes = [C.POINTER(Params)]
        lib.hil_params_hash.restype = C.c_uint32
        lib.hil_core_fields.argtypes = [C.c_uint8, C.POINTER(C.c_uint8)]
        lib.hil_core_fields.restype = C.POINTER(Field)
        lib.hil_core_constants.argtypes = [C.POINTER(C.c_uint8)]
        lib.hil_core_constants.restype = C.POINTER(Const)
        check_layout(lib, path)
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
        self._step = self.lib.hil_ctrl_step_diag  # the step and its SI units in one call
        self._sp, self._op = C.byref(self._sensor), C.byref(self.out)

    def reset(self) -> None:
        self.lib.hil_ctrl_reset(self._state)

    def _load(self, s: SensorFrame) -> None:
        sensor = self._sensor
        sensor.gyro, sensor.acc_x, sensor.acc_z = s.gyro, s.acc_x, s.acc_z
        sensor.enc_l, sensor.enc_r = s.enc_l, s.enc_r

    def step(self, s: SensorFrame) -> Output:
        self._load(s)
        self._step(self._state, self._sp, self._op)
        return self.out

    def model_affine(self, state: tuple[float, float, float, float]) -> tuple[float, ...]:
        """The controller's model: (fx, bx, f, b) with x'' = fx + bx tau, theta'' = f + b tau."""
        s = (C.c_float * 4)(*state)
        outs = [C.c_float() for _ in range(4)]
        self.lib.hil_model_affine(C.byref(self.params), s, *[C.byref(o) for o in outs])
        return tuple(o.value for o in outs)


class RefCore(Core):
    """The float reference of the step (firmware/ref/hil_ref.c): the controller as it was
    before the step went to fixed point, for tests that bound the fixed-point step's
    differences. Not used by any run."""

    def __init__(self, params: Params, lib: C.CDLL | None = None) -> None:  # noqa: D107
        self.lib = lib or load_lib()
        self.params = params
        self._state = C.create_string_buffer(self.lib.hil_ref_size())
        self._sensor = Sensor()
        self.out = Output()
        self.lib.hil_ref_init(self._state, C.byref(self.params))
        self._sp, self._op = C.byref(self._sensor), C.byref(self.out)

    def reset(self) -> None:
        self.lib.hil_ref_reset(self._state)

    def step(self, s: SensorFrame) -> Output:
        self._load(s)
        self.lib.hil_ref_step(self._state, self._sp, self._op)
        return self.out


def fixed_constants(params: Params) -> list[int]:
    """hil_fxk_init(params): the step's constants in fixed point, as the int32 values of
    hil_fxk_t in order (the firmware's build compiles them in)."""
    lib = load_lib()
    buf = (C.c_int32 * (lib.hil_fxk_size() // 4))()
    lib.hil_fxk_init(C.byref(buf), C.byref(params))
    return list(buf)


def model_linear(params: Params) -> tuple[list[list[float]], list[float]]:
    """The core's model linearised upright: A, B of ds/dt = A s + B tau, s = (theta, x',
    theta')."""
    a, b = (C.c_float * 3 * 3)(), (C.c_float * 3)()
    load_lib().hil_model_linear(C.byref(params), C.byref(a), C.byref(b))
    return [list(row) for row in a], list(b)


def fixed(x: float, q: int) -> int:
    """x in Q``q`` as the core converts a float (lroundf: halves away from zero), saturated
    to int32."""
    v = math.floor(abs(x) * 2**q + 0.5)
    return int(math.copysign(min(v, 2**31 - 1), x))


class QpSolver:
    """The core's horizon-MPC solver for one design (``params.qp``): the box at a motor
    speed, the warm start and the fixed-point iterations, as a control step runs them,
    with the float values converted to the QP's formats as the core's float step does."""

    def __init__(self, params: Params) -> None:
        self.params, self.lib = params, load_lib()
        self.plan = (C.c_int16 * QP_MAX_BLOCKS)()

    def box(self, motor_speed: float) -> tuple[int, int]:
        """lo, hi in Q12 of qp.u_scale at ``motor_speed`` [rad/s]."""
        lo, hi = C.c_int16(), C.c_int16()
        self.lib.hil_qp_box(C.byref(self.params.qp), fixed(motor_speed, QP_Q_SPEED),
                            C.byref(lo), C.byref(hi))
        return lo.value, hi.value

    def solve(self, s: tuple[float, float, float], c: float, box: tuple[int, int],
              iterations: int, warm: bool = True) -> list[int]:
        """One step for the predicted state ``s`` (pitch, axle speed, pitch rate) and TDC's
        share ``c`` [N m]: the plan (Q12) after ``iterations`` from the last plan shifted
        by a sample (``warm``) or from 0."""
        qp = C.byref(self.params.qp)
        if warm:
            self.lib.hil_qp_warm_start(qp, C.byref(self.plan))
        else:
            self.plan = (C.c_int16 * QP_MAX_BLOCKS)()
        sq = (C.c_int32 * 3)(fixed(s[0], QP_Q_PITCH), fixed(s[1], QP_Q_SPEED),
                             fixed(s[2], QP_Q_SPEED))
        self.lib.hil_qp_solve(qp, C.byref(sq), fixed(c, QP_Q_TORQUE), box[0], box[1],
                              iterations, C.byref(self.plan))
        return list(self.plan[:self.params.qp.blocks])

    def torque(self) -> float:
        """The last plan's first block [N m] (the core's Q16)."""
        return self.lib.hil_qp_torque(C.byref(self.params.qp), C.byref(self.plan)) / 2**QP_Q_TORQUE
