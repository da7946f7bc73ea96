"""The controller's parameters for a run: config/ -> the core's hil_params_t.

One assembly for every place that needs them: the SIL core (hil_bench.core), the firmware's
``params_gen.h`` (hil_bench.codegen) and the handshake's parameter check all take the
struct ``params_for_run`` gives, so the host build and the firmware carry the same bits and
``params_hash`` (the core's hil_params_hash()) tells them apart. A run assembles it once
(hil_bench.runner.targets) and passes it along: for the horizon modes it holds the QP
designed by hil_bench.hmpc.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from hil_bench.config import HORIZON_MODES, RunConfig
from hil_bench.core import CURRENTS, ESTIMATORS, MODES, MOTOR_PM, MOTOR_SERIES, Params, Qp
from hil_bench.plant.plant import motor_params
from hil_bench.schema import ConfigError

if TYPE_CHECKING:
    from hil_bench.hmpc import QpDesign

def params_for_run(run: RunConfig) -> Params:
    """The controller's parameters: the vehicle's nominal values (no scenario mismatch),
    the controller settings and the scenario's controller choices."""
    v, cs, sc = run.vehicle, run.controller, run.scenario
    b, mot = v.body, motor_params(run)
    params = Params(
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
        est_gate=math.tan(math.radians(cs.estimator.gate_deg)),
        innov_alpha=cs.estimator.innovation_alpha,
        obs_gain=cs.lower.observer_gain,
        k_pitch=cs.mpc.k_pitch, k_rate=cs.mpc.k_rate, k_speed=cs.mpc.k_speed,
        tdc_gain=cs.tdc.gain, tdc_alpha=cs.tdc.alpha, h_max=cs.tdc.h_max,
        tilt_cutoff=math.radians(cs.safety.tilt_cutoff_deg),
        mode=MODES[sc.controller.mode],
        motor_type=MOTOR_SERIES if mot.series else MOTOR_PM,
        predict_delay=run.predict_delay,
        tdc_delay=run.tdc_delay,
        est_kind=ESTIMATORS[cs.estimator.kind],
        current_kind=CURRENTS[cs.lower.current],
        est_recover=recover_samples(cs.estimator.recover_s, v.sampling.rate_hz),
    )  # fmt: skip
    if sc.controller.mode in HORIZON_MODES:
        # Here, not at the top: hmpc imports scipy.linalg and scipy.optimize (a quarter of
        # a second), which only a run of a horizon mode needs. No circle: hmpc imports
        # nothing of this module.
        from hil_bench import hmpc

        params.qp = qp_struct(hmpc.design(params, run.controller.hmpc))
    return params


def recover_samples(recover_s: float, rate_hz: float) -> int:
    """The kinematic estimator's recovery time in samples (the core's uint16)."""
    n = round(recover_s * rate_hz)
    if n > 0xFFFF:
        raise ConfigError(
            f"estimator.recover_s = {recover_s:g} is {n} samples at {rate_hz:g} Hz: at most 65535"
        )
    return n


def qp_struct(d: QpDesign) -> Qp:
    """The design as the core's hil_qp_t (fixed point)."""
    qp, n = Qp(), len(d.blocks)
    (g, shifts), m, nxt = d.gradient_fixed, d.m_q15, d.next_block
    for i in range(n):
        for j in range(n):
            qp.m[i][j] = int(m[i, j])
        for j in range(len(shifts)):
            qp.g[i][j] = int(g[i, j])
        qp.next[i] = nxt[i]
    for j, sh in enumerate(shifts):
        qp.shift[j] = sh
    qp.u_scale = d.u_scale
    qp.beta, qp.blocks, qp.iterations = d.beta_q15, n, d.iterations
    mf = d.motor
    qp.a, qp.k_hi, qp.k_lo, qp.k_sh = mf.a, mf.k_hi, mf.k_lo, mf.k_sh
    qp.u_q, qp.u_shift, qp.series = mf.u_q, mf.u_shift, int(mf.series)
    return qp


def params_hash(params: Params) -> int:
    """FNV-1a 32 over the struct's bytes, as hil_params_hash() in the core computes it."""
    h = 2166136261
    for byte in bytes(params):
        h = ((h ^ byte) * 16777619) & 0xFFFFFFFF
    return h
