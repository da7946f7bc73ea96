/*
 * hil_core.c - the hierarchical TWPTR controller (see hil_core.h and docs/controller.md).
 *
 * One step per sample k:
 *   1. estimator: pitch from gyro + accelerometer (complementary filter), axle speed from
 *      the encoders (which measure the wheel relative to the body) plus the gyro;
 *   2. TDC (lower layer): h_hat = measured pitch acceleration over [k-1, k] minus what the
 *      model says the torque that really acted then should have given;
 *   3. MPC (upper layer): RK4-predict the state at the sample where the new command will
 *      act, over the torques already committed, then choose the torque by inverse dynamics
 *      so that the pitch acceleration there follows the desired closed-loop law;
 *   4. motor inversion: torque -> current (eq. 28) -> voltage (eq. 30) -> PWM duty.
 */
#include "hil_core.h"

#include <math.h>

#define HIL_PI 3.14159265f

static float clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }

void hil_model_affine(const hil_params_t *p, const float s[4], float *fx, float *bx, float *f,
                      float *b) {
    const float sn = sinf(s[1]);
    const float cs = cosf(s[1]);
    const float xd = s[2];
    const float thd = s[3];
    /* Mass matrix of q = [x, theta] (Euler-Lagrange, DESIGN.md section 3). */
    const float m11 = p->M + 2.0f * p->m + 2.0f * p->Iw / (p->r * p->r);
    const float m12 = p->M * p->l * cs;
    const float m22 = p->Ip + p->M * p->l * p->l;
    const float inv_det = 1.0f / (m11 * m22 - m12 * m12);
    /* Generalised forces without the motor torque: centripetal, friction, gravity. */
    const float w_rel = xd / p->r - thd; /* wheel speed relative to the body */
    const float q1 = p->M * p->l * sn * thd * thd - p->b_m * w_rel / p->r - p->b_w * xd / (p->r * p->r);
    const float q2 = p->M * p->g * p->l * sn + p->b_m * w_rel;
    /* The motor torque enters as B tau with B = [1/r, -1]. */
    *fx = (m22 * q1 - m12 * q2) * inv_det;
    *f = (m11 * q2 - m12 * q1) * inv_det;
    *bx = (m22 / p->r + m12) * inv_det;
    *b = -(m12 / p->r + m11) * inv_det;
}

/* ds/dt of s = {x, theta, x', theta'} under torque tau plus an extra pitch acceleration h. */
static void deriv(const hil_params_t *p, const float s[4], float tau, float h, float ds[4]) {
    float fx, bx, f, b;
    hil_model_affine(p, s, &fx, &bx, &f, &b);
    ds[0] = s[2];
    ds[1] = s[3];
    ds[2] = fx + bx * tau;
    ds[3] = f + b * tau + h;
}

/* One classic RK4 step of length dt. */
static void rk4(const hil_params_t *p, float s[4], float tau, float h, float dt) {
    float k1[4], k2[4], k3[4], k4[4], tmp[4];
    int i;
    deriv(p, s, tau, h, k1);
    for (i = 0; i < 4; i++) tmp[i] = s[i] + 0.5f * dt * k1[i];
    deriv(p, tmp, tau, h, k2);
    for (i = 0; i < 4; i++) tmp[i] = s[i] + 0.5f * dt * k2[i];
    deriv(p, tmp, tau, h, k3);
    for (i = 0; i < 4; i++) tmp[i] = s[i] + dt * k3[i];
    deriv(p, tmp, tau, h, k4);
    for (i = 0; i < 4; i++) s[i] += dt / 6.0f * (k1[i] + 2.0f * k2[i] + 2.0f * k3[i] + k4[i]);
}

/* Torque commanded `age` samples before the newest entry (age 0 = command of sample k-1). */
static float hist_at(const hil_ctrl_t *c, unsigned age) {
    unsigned idx = (c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN;
    return c->tau_hist[idx];
}

static void hist_push(hil_ctrl_t *c, float tau) {
    c->hist_head = (uint8_t)((c->hist_head + 1u) % HIL_HIST_LEN);
    c->tau_hist[c->hist_head] = tau;
}

void hil_ctrl_init(hil_ctrl_t *c, const hil_params_t *p) {
    c->p = p;
    hil_ctrl_reset(c);
}

void hil_ctrl_reset(hil_ctrl_t *c) {
    unsigned i;
    c->started = 0;
    c->hist_head = 0;
    c->pitch = 0.0f;
    c->speed = 0.0f;
    c->prev_rate = 0.0f;
    c->prev_enc_sum = 0;
    c->prev_fx = 0.0f;
    c->prev_bx = 0.0f;
    c->prev_f = 0.0f;
    c->prev_b = 0.0f;
    c->h_hat = 0.0f;
    c->i_prev = 0.0f;
    for (i = 0; i < HIL_HIST_LEN; i++) c->tau_hist[i] = 0.0f;
}

/* Torque per wheel -> current demand, clipped to the driver's limit. */
static float current_for_torque(const hil_params_t *p, float tau_w) {
    float i;
    if (p->motor_type == HIL_MOTOR_SERIES) {
        i = sqrtf(fabsf(tau_w) / p->K); /* eq. 28: tau = K i^2, sign by field reversal */
        if (tau_w < 0.0f) i = -i;
    } else {
        i = tau_w / p->K;
    }
    return i;
}

static float torque_for_current(const hil_params_t *p, float i) {
    return p->motor_type == HIL_MOTOR_SERIES ? p->K * i * fabsf(i) : p->K * i;
}

/* Estimator. The accelerometer reads specific force in body axes,
 *   f_x = x'' cos th + h th'' - g sin th,   f_z = x'' sin th - h th'^2 + g cos th,
 * so gravity alone gives the pitch once the vehicle's own accelerations are taken out:
 * th'' from the gyro, x'' from the model and the torque that acted over the last period.
 * Without that, every wheel acceleration tilts the estimate (x''/g rad) and closes a loop
 * through the controller. */
static void estimate(hil_ctrl_t *c, const hil_sensor_t *s, float rate, float xdd, float thdd) {
    const hil_params_t *p = c->p;
    const float to_ms2 = 9.80665f / p->acc_lsb_per_g;
    const float fx = (float)s->acc_x * to_ms2;
    const float fz = (float)s->acc_z * to_ms2;
    /* Sum of both encoders in wrapping arithmetic, so the counters may overflow freely. */
    const uint32_t enc_sum = (uint32_t)s->enc_l + (uint32_t)s->enc_r;
    if (!c->started) {
        c->pitch = atan2f(-fx, fz);
        c->speed = 0.0f;
    } else {
        const float sn = sinf(c->pitch);
        const float cs = cosf(c->pitch);
        const float h = p->acc_height;
        const float pitch_acc =
            atan2f(xdd * cs + h * thdd - fx, fz - xdd * sn + h * rate * rate);
        const float a = p->comp_tau / (p->comp_tau + p->T);
        const float mean_rate = 0.5f * (rate + c->prev_rate);
        const int32_t d_sum = (int32_t)(enc_sum - c->prev_enc_sum);
        /* Encoders see the wheel relative to the body: wheel rate = relative + pitch rate. */
        const float wheel_rate =
            0.5f * (float)d_sum * (2.0f * HIL_PI / p->enc_cpr) / p->T + mean_rate;
        c->pitch = a * (c->pitch + mean_rate * p->T) + (1.0f - a) * pitch_acc;
        c->speed += p->speed_alpha * (p->r * wheel_rate - c->speed);
    }
    c->prev_enc_sum = enc_sum;
}

void hil_ctrl_step(hil_ctrl_t *c, const hil_sensor_t *s, hil_output_t *out) {
    const hil_params_t *p = c->p;
    const float rate = (float)s->gyro / p->gyro_lsb_per_dps * (HIL_PI / 180.0f);
    float st[4], fx_now = 0.0f, bx_now = 0.0f, f_now = 0.0f, b_now = 0.0f, f, b, fx, bx;
    float tau, i_cmd, v, duty, w;
    unsigned j;
    uint8_t flags = 0;
    const uint8_t use_tdc = p->mode == HIL_MODE_MPC_TDC;
    /* Over [k-1, k]: the torque that really acted (issued 1 + tdc_delay samples before k-1)
     * and the pitch acceleration the gyro saw. */
    const float tau_acting = hist_at(c, 1u + p->tdc_delay);
    const float thdd_meas = c->started ? (rate - c->prev_rate) / p->T : 0.0f;

    /* TDC estimate of the unknown pitch dynamics: measured pitch acceleration minus the
     * model's answer to that torque. Kept in every mode (the estimator uses it); fed back
     * into the torque only in mpc+tdc. */
    if (c->started >= 2u) {
        const float h_raw = thdd_meas - c->prev_f - c->prev_b * tau_acting;
        c->h_hat += p->tdc_alpha * (h_raw - c->h_hat);
        c->h_hat = clampf(c->h_hat, -p->h_max, p->h_max);
    }
    /* Axle acceleration over [k-1, k] from the model, with h_hat read as a torque on the body
     * (which moves the axle by -m12/m11 of what it does to the pitch). */
    float xdd_model = 0.0f;
    if (c->started) {
        const float m11 = p->M + 2.0f * p->m + 2.0f * p->Iw / (p->r * p->r);
        const float m12 = p->M * p->l * cosf(c->pitch);
        xdd_model = c->prev_fx + c->prev_bx * tau_acting - m12 / m11 * c->h_hat;
    }

    estimate(c, s, rate, xdd_model, thdd_meas);
    out->pitch = c->pitch;
    out->pitch_rate = rate;
    out->speed = c->speed;
    const float h = use_tdc ? p->tdc_gain * c->h_hat : 0.0f;

    /* MPC: predict over the 1 + predict_delay periods until the new command acts. The
     * torque acting over period j was issued predict_delay - j samples before k-1. */
    st[0] = 0.0f;
    st[1] = c->pitch;
    st[2] = c->speed;
    st[3] = rate;
    hil_model_affine(p, st, &fx_now, &bx_now, &f_now, &b_now);
    for (j = 0; j <= p->predict_delay; j++) rk4(p, st, hist_at(c, p->predict_delay - j), h, p->T);
    hil_model_affine(p, st, &fx, &bx, &f, &b);
    const float accel_des = -(p->k_pitch * st[1] + p->k_rate * st[3] + p->k_speed * st[2]);
    const float tau_mpc = (accel_des - f) / b;
    tau = tau_mpc - h / b;

    out->pred_pitch = st[1];
    out->pred_rate = st[3];
    out->pred_speed = st[2];
    out->accel_des = accel_des;
    out->tau_mpc = tau_mpc;
    out->h_hat = c->h_hat;

    if (p->mode == HIL_MODE_NONE || fabsf(c->pitch) > p->tilt_cutoff) {
        if (p->mode != HIL_MODE_NONE) flags |= HIL_FLAG_TILT_CUTOFF;
        tau = 0.0f;
        i_cmd = 0.0f;
        v = 0.0f;
        duty = 0.0f;
    } else {
        flags |= HIL_FLAG_BALANCING;
        /* Lower layer: torque -> current (limit) -> voltage (eq. 30) -> duty. */
        i_cmd = current_for_torque(p, 0.5f * tau);
        if (fabsf(i_cmd) > p->i_max) {
            i_cmd = clampf(i_cmd, -p->i_max, p->i_max);
            flags |= HIL_FLAG_SATURATED;
        }
        tau = 2.0f * torque_for_current(p, i_cmd);
        w = st[2] / p->r - st[3]; /* motor speed relative to the body where tau will act */
        v = p->L * (i_cmd - c->i_prev) / p->T + p->R * i_cmd;
        v += p->motor_type == HIL_MOTOR_SERIES ? p->K * fabsf(i_cmd) * w : p->Ke * w;
        duty = v / p->v_bat;
        if (fabsf(duty) > 1.0f) {
            duty = clampf(duty, -1.0f, 1.0f);
            flags |= HIL_FLAG_SATURATED;
        }
    }
    c->i_prev = i_cmd;
    hist_push(c, tau);
    c->prev_fx = fx_now;
    c->prev_bx = bx_now;
    c->prev_f = f_now;
    c->prev_b = b_now;
    c->prev_rate = rate;
    if (c->started < 2u) c->started++;

    out->tau_cmd = tau;
    out->i_cmd = i_cmd;
    out->v_cmd = v;
    out->flags = flags;
    out->duty[0] = (int16_t)lroundf(duty * 32767.0f);
    out->duty[1] = out->duty[0];
}

void hil_core_abi(hil_core_abi_t *abi) {
    abi->params = (uint16_t)sizeof(hil_params_t);
    abi->sensor = (uint16_t)sizeof(hil_sensor_t);
    abi->output = (uint16_t)sizeof(hil_output_t);
    abi->ctrl = (uint16_t)sizeof(hil_ctrl_t);
}
