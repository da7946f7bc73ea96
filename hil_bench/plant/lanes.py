"""The plant of many SIL runs at once ("lanes"): compiled kernels over arrays of B states.

Each kernel steps every lane by the functions one run uses (hil_bench.plant.dynamics,
.disturbance, .sensors), so a lane takes the same operations in the same order as
Plant.sense / columns / integrate and gives the same bits. A lane's state is a row of each
array; its record is the column ``rec[:, b]`` of records.DTYPE (sample-major, so that a
sample's writes of all lanes are adjacent in memory). Lanes do not touch each other:
their noise comes from their own generator (drawn a block at a time, hil_bench.lanes).
"""

from __future__ import annotations

import numpy as np

from hil_bench.plant.disturbance import lean_torque_at, push_at
from hil_bench.plant.dynamics import accel, integrate_substeps, motor_torque
from hil_bench.plant.jit import ENABLED
from hil_bench.plant.sensors import frame_values, raw_values

if ENABLED:
    import numba
    from numba.np.unsafe.ndarray import to_fixed_tuple

    kernel = numba.njit(cache=True)
else:  # without numba the kernels run as Python (slow, the same results)

    def to_fixed_tuple(a: np.ndarray, n: int) -> tuple[float, ...]:
        return tuple(float(v) for v in a[:n])

    def kernel(fn):  # type: ignore[no-untyped-def]
        return fn

N_CONSTANTS, N_DISTURBANCE, N_SENSOR = 17, 7, 8  # dynamics.Constants, Disturbance, sensors


@kernel
def sense_and_integrate(k: int, k0: int, period: float, rec: np.ndarray, y: np.ndarray,
                        fell: np.ndarray, fall_t: np.ndarray, c: np.ndarray, d: np.ndarray,
                        sk: np.ndarray, gyro_lsb: np.ndarray, noise: np.ndarray,
                        sub_h: np.ndarray, substeps: np.ndarray, fall_pitch: np.ndarray,
                        delay: np.ndarray, v_scale: np.ndarray, mask: np.ndarray,
                        lost: np.ndarray, raw: np.ndarray, true_enc: np.ndarray,
                        sens16: np.ndarray, sens32: np.ndarray) -> None:
    """Sample k of every lane: the raw sensors into ``sens16``/``sens32`` (hil_sensor_t
    rows) and the plant's columns into ``rec[k]``, then the plant over [t_k, t_(k+1))
    with the duty commanded at sample k - 1 - delay (0 before the first). ``noise`` is a
    block of each lane's sensor noise (lane, 3 per sample) that starts at sample ``k0``.

    For a lane's sensor faults (applied after this, hil_bench.lanes) ``raw`` gets the values
    before rounding and the encoder count of the last sample (rate, accel x, accel z, last
    count); ``true_enc`` holds each lane's encoder count without lost edges, ``lost`` the
    edges lost so far per encoder, ``mask`` the active faults' bits."""
    t = k * period
    for b in range(y.shape[0]):
        yb = (y[b, 0], y[b, 1], y[b, 2], y[b, 3], y[b, 4], y[b, 5])
        cb = to_fixed_tuple(c[b], N_CONSTANTS)
        db = to_fixed_tuple(d[b], N_DISTURBANCE)
        xdd, thdd = 0.0, 0.0
        tau, f = lean_torque_at(t, db), push_at(t, db)  # once: sensors, record, integration
        if not fell[b]:
            a = accel(yb, 0.0, 0.0, tau, f, cb)  # = deriv_at(t, ...), as Plant.sense
            xdd, thdd = a[2], a[3]
        i = 3 * (k - k0)
        rate, acc_x, acc_z, enc = raw_values(yb, xdd, thdd, noise[b, i], noise[b, i + 1],
                                             noise[b, i + 2], to_fixed_tuple(sk[b], N_SENSOR))
        r = rec[k, b]
        r["k"], r["t"] = k, t
        r["x"], r["pitch"], r["speed"], r["pitch_rate"] = yb[0], yb[1], yb[2], yb[3]
        r["i_l"], r["i_r"] = yb[4], yb[5]
        r["motor_torque"] = motor_torque(yb, cb)
        r["lean_torque"], r["push_force"] = tau, f
        r["active_faults"] = mask[b]
        gyro, ax, az, enc_l, enc_r = frame_values(rate, acc_x, acc_z, enc, gyro_lsb[b],
                                                  lost[b, 0], lost[b, 1])
        r["gyro"] = sens16[b, 0] = gyro
        r["acc_x"] = sens16[b, 1] = ax
        r["acc_z"] = sens16[b, 2] = az
        r["enc_l"] = sens32[b, 2] = enc_l
        r["enc_r"] = sens32[b, 3] = enc_r
        raw[b, 0], raw[b, 1], raw[b, 2], raw[b, 3] = rate, acc_x, acc_z, true_enc[b]
        true_enc[b] = enc
        j = k - 1 - delay[b]
        dl, dr = (rec[j, b]["duty_l"], rec[j, b]["duty_r"]) if j >= 0 else (0, 0)
        r["duty_act_l"], r["duty_act_r"] = dl, dr
        if not fell[b]:
            yb, down, ft = integrate_substeps(yb, t, sub_h[b], substeps[b], dl * v_scale[b],
                                              dr * v_scale[b], cb, db, fall_pitch[b], tau, f)
            if down:
                fell[b], fall_t[b] = True, ft
            for m in range(6):
                y[b, m] = yb[m]


@kernel
def record_control(k: int, rec: np.ndarray, duty: np.ndarray, flags: np.ndarray,
                   out: np.ndarray) -> None:
    """Sample k's controller outputs (hil_diag_t rows: ``duty``, ``flags`` and the floats
    ``out`` in core.OUTPUT_FLOATS order) into ``rec[k]``, as CoreEndpoint.collect
    names them."""
    for b in range(rec.shape[1]):
        r = rec[k, b]
        r["duty_l"], r["duty_r"], r["flags"] = duty[b, 0], duty[b, 1], flags[b]
        r["est_pitch"], r["est_rate"], r["est_speed"] = out[b, 0], out[b, 1], out[b, 2]
        r["accel_des"], r["tau_mpc"], r["h_hat"] = out[b, 6], out[b, 7], out[b, 8]
        r["tau_cmd"], r["i_cmd"], r["v_cmd"], r["i_obs"] = out[b, 9], out[b, 10], out[b, 11], \
            out[b, 12]
        r["fw_cycles"], r["rtt_ms"], r["lateness_us"] = 0, np.nan, np.nan
        r["missed"], r["valid"] = 0, 1


@kernel
def run_samples(k_from: int, k_to: int, k0: int, period: float, rec: np.ndarray, y: np.ndarray,
                fell: np.ndarray, fall_t: np.ndarray, c: np.ndarray, d: np.ndarray,
                sk: np.ndarray, gyro_lsb: np.ndarray, noise: np.ndarray, sub_h: np.ndarray,
                substeps: np.ndarray, fall_pitch: np.ndarray, delay: np.ndarray,
                v_scale: np.ndarray, mask: np.ndarray, lost: np.ndarray, raw: np.ndarray,
                true_enc: np.ndarray, sens16: np.ndarray, sens32: np.ndarray, step: object,
                state: np.ndarray, sensors: np.ndarray, outputs: np.ndarray, duty: np.ndarray,
                flags: np.ndarray, out: np.ndarray) -> None:
    """Samples k_from..k_to - 1 of every lane, each as hil_bench.lanes steps one: the
    plant (sense_and_integrate), the controllers (``step``: the core's
    hil_ctrl_step_batch, called through its address on the byte arrays ``state``,
    ``sensors`` and ``outputs`` that ``sens16``... view), their outputs recorded. For spans
    with no event and no sensor fault: one call instead of three dispatches a sample."""
    n = y.shape[0]
    for k in range(k_from, k_to):
        sense_and_integrate(k, k0, period, rec, y, fell, fall_t, c, d, sk, gyro_lsb, noise,
                            sub_h, substeps, fall_pitch, delay, v_scale, mask, lost, raw,
                            true_enc, sens16, sens32)
        step(state.ctypes, sensors.ctypes, outputs.ctypes, n)
        record_control(k, rec, duty, flags, out)
