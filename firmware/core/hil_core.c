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

/* HIL_MARK(stage): the step enters a stage (HIL_STAGE_*, hil_core.h). The AVR build defines
 * it (avr/hil_mark.h, put in front of every source by the Makefile) as one write to GPIOR0,
 * which the virtual MCU's --profile times, so the firmware that is profiled is the one that
 * ships. Elsewhere it is nothing. */
#ifndef HIL_MARK
#define HIL_MARK(stage) ((void)0)
#endif

/* hil_params_hash() hashes the raw bytes: there must be no padding (the uint8 fields
 * come last, after the floats). */
typedef char hil_params_has_no_padding
	[(sizeof(hil_params_t) == offsetof(hil_params_t, tdc_delay) + 1u) ? 1 : -1];

static float clampf(float v, float lo, float hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

/* sin and cos together. Below 0.5 rad (the vehicle is upright well inside that: the tilt
 * cutoff is 20 deg) Taylor series to x^7 / x^8, exact to float precision and several times
 * cheaper than sinf + cosf in avr-libc; beyond it the library functions. */
static void sincos_(float x, float *sn, float *cs)
{
	if (fabsf(x) < 0.5f) {
		const float x2 = x * x;
		/* multiplications by constant reciprocals: a float division costs 3.5 of them */
		*sn = x * (1.0f - x2 * (1.0f / 6.0f) *
		                      (1.0f - x2 * (1.0f / 20.0f) * (1.0f - x2 * (1.0f / 42.0f))));
		*cs = 1.0f - x2 * 0.5f *
		                 (1.0f - x2 * (1.0f / 12.0f) *
		                             (1.0f - x2 * (1.0f / 30.0f) * (1.0f - x2 * (1.0f / 56.0f))));
	} else {
		*sn = sinf(x);
		*cs = cosf(x);
	}
}

static void model_init(hil_model_t *k, const hil_params_t *p)
{
	k->inv_r = 1.0f / p->r;
	k->m11 = p->M + 2.0f * p->m + 2.0f * p->Iw * k->inv_r * k->inv_r;
	k->m22 = p->Ip + p->M * p->l * p->l;
	k->ml = p->M * p->l;
	k->mgl = p->M * p->g * p->l;
	k->m11m22 = k->m11 * k->m22;
	k->m22_r = k->m22 * k->inv_r;
	k->b_m = p->b_m;
	k->b_m_r = p->b_m * k->inv_r;
	k->b_w_r2 = p->b_w * k->inv_r * k->inv_r;
	k->inv_K = 1.0f / p->K;
	k->inv_v_bat = 1.0f / p->v_bat;
	k->inv_T = 1.0f / p->T;
	k->comp_a = p->comp_tau / (p->comp_tau + p->T);
	k->gyro_scale = (HIL_PI / 180.0f) / p->gyro_lsb_per_dps;
	k->acc_scale = 9.80665f / p->acc_lsb_per_g;
	k->enc_scale = 0.5f * (2.0f * HIL_PI / p->enc_cpr) * k->inv_T;
}

/* Exact sine and cosine at one angle, from which nearby angles are had cheaply. */
typedef struct {
	float th, sn, cs;
} trig_t;

static void trig_at(trig_t *t, float th)
{
	t->th = th;
	sincos_(th, &t->sn, &t->cs);
}

/* sin and cos of th by the angle-addition rule from the anchor a: within one sample the
 * pitch moves by well under 0.02 rad, where sin d = d - d^3/6 and cos d = 1 - d^2/2 are
 * exact to 7e-9. Five multiplications instead of a series each. */
static void trig_near(const trig_t *a, float th, float *sn, float *cs)
{
	const float d = th - a->th;
	if (fabsf(d) < 0.02f) {
		const float d2 = d * d;
		const float sd = d * (1.0f - d2 * (1.0f / 6.0f));
		const float cd = 1.0f - d2 * 0.5f;
		*sn = a->sn * cd + a->cs * sd;
		*cs = a->cs * cd - a->sn * sd;
	} else {
		sincos_(th, sn, cs);
	}
}

/* The predicted state: the axle position does not enter the dynamics, so it is left out. */
enum { TH = 0, XD = 1, THD = 2, NS = 3 };

/* Generalised forces without the motor torque (centripetal, friction, gravity) and the
 * mass matrix's off-diagonal term and inverse determinant at state s.
 * Mass matrix and forces: docs/model.md. */
static void forces(const hil_model_t *k, const float s[NS], float sn, float cs, float *q1,
                   float *q2, float *m12, float *inv_det)
{
	const float w_rel = s[XD] * k->inv_r - s[THD]; /* wheel speed relative to the body */
	*m12 = k->ml * cs;
	*inv_det = 1.0f / (k->m11m22 - *m12 * *m12);
	*q1 = k->ml * sn * (s[THD] * s[THD]) - k->b_m_r * w_rel - k->b_w_r2 * s[XD];
	*q2 = k->mgl * sn + k->b_m * w_rel;
}

/* theta'' = f + b tau and x'' = fx + bx tau at s. The motor torque enters as B tau with
 * B = [1/r, -1]. */
static void affine(const hil_model_t *k, const float s[NS], float sn, float cs, float *fx,
                   float *bx, float *f, float *b)
{
	float q1, q2, m12, inv_det;
	forces(k, s, sn, cs, &q1, &q2, &m12, &inv_det);
	*fx = (k->m22 * q1 - m12 * q2) * inv_det;
	*f = (k->m11 * q2 - m12 * q1) * inv_det;
	*bx = (k->m22_r + m12) * inv_det;
	*b = -(m12 * k->inv_r + k->m11) * inv_det;
}

void hil_model_affine(const hil_params_t *p, const float s[4], float *fx, float *bx, float *f,
                      float *b)
{
	hil_model_t k;
	float sn, cs;
	const float st[NS] = {s[1], s[2], s[3]};
	model_init(&k, p);
	sincos_(s[1], &sn, &cs);
	affine(&k, st, sn, cs, fx, bx, f, b);
}

/* ds/dt under torque tau plus an extra pitch acceleration h (the torque folded into the
 * forces first: fewer multiplications than through the affine form). */
static void deriv(const hil_model_t *k, const trig_t *a, const float s[NS], float tau, float h,
                  float ds[NS])
{
	float sn, cs, q1, q2, m12, inv_det;
	trig_near(a, s[TH], &sn, &cs);
	forces(k, s, sn, cs, &q1, &q2, &m12, &inv_det);
	q1 += tau * k->inv_r;
	q2 -= tau;
	ds[TH] = s[THD];
	ds[XD] = (k->m22 * q1 - m12 * q2) * inv_det;
	ds[THD] = (k->m11 * q2 - m12 * q1) * inv_det + h;
}

/* One classic RK4 step of length dt from s, whose derivative k1 the caller has. */
static void rk4(const hil_model_t *k, const trig_t *a, float s[NS], const float k1[NS], float tau,
                float h, float dt)
{
	float k2[NS], k3[NS], k4[NS], tmp[NS];
	int i;
	const float half = 0.5f * dt;
	for (i = 0; i < NS; i++)
		tmp[i] = s[i] + half * k1[i];
	deriv(k, a, tmp, tau, h, k2);
	for (i = 0; i < NS; i++)
		tmp[i] = s[i] + half * k2[i];
	deriv(k, a, tmp, tau, h, k3);
	for (i = 0; i < NS; i++)
		tmp[i] = s[i] + dt * k3[i];
	deriv(k, a, tmp, tau, h, k4);
	const float sixth = dt * (1.0f / 6.0f);
	for (i = 0; i < NS; i++)
		s[i] += sixth * (k1[i] + 2.0f * (k2[i] + k3[i]) + k4[i]);
}

/* Torque commanded `age` samples before the newest entry (age 0 = command of sample k-1). */
static float hist_at(const hil_ctrl_t *c, unsigned age)
{
	unsigned idx = (c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN;
	return c->tau_hist[idx];
}

static void hist_push(hil_ctrl_t *c, float tau)
{
	c->hist_head = (uint8_t)((c->hist_head + 1u) % HIL_HIST_LEN);
	c->tau_hist[c->hist_head] = tau;
}

void hil_ctrl_init(hil_ctrl_t *c, const hil_params_t *p)
{
	c->p = p;
	model_init(&c->k, p);
	c->have_pitch = 0;
	c->pitch = 0.0f;
	c->speed = 0.0f;
	c->sn = 0.0f;
	c->cs = 1.0f;
	hil_ctrl_reset(c);
}

void hil_ctrl_reset(hil_ctrl_t *c)
{
	unsigned i;
	c->started = 0;
	c->hist_head = 0;
	c->prev_rate = 0.0f;
	c->prev_enc_sum = 0;
	c->prev_fx = 0.0f;
	c->prev_bx = 0.0f;
	c->prev_f = 0.0f;
	c->prev_b = 0.0f;
	c->h_hat = 0.0f;
	c->i_prev = 0.0f;
	for (i = 0; i < HIL_HIST_LEN; i++)
		c->tau_hist[i] = 0.0f;
}

/* Torque per wheel -> current demand, clipped to the driver's limit. */
static float current_for_torque(const hil_ctrl_t *c, float tau_w)
{
	float i;
	if (c->p->motor_type == HIL_MOTOR_SERIES) {
		i = sqrtf(fabsf(tau_w) * c->k.inv_K); /* eq. 28: tau = K i^2, sign by field reversal */
		if (tau_w < 0.0f)
			i = -i;
	} else {
		i = tau_w * c->k.inv_K;
	}
	return i;
}

static float torque_for_current(const hil_params_t *p, float i)
{
	return p->motor_type == HIL_MOTOR_SERIES ? p->K * i * fabsf(i) : p->K * i;
}

/* Estimator. The accelerometer reads specific force in body axes,
 *   f_x = x'' cos th + h th'' - g sin th,   f_z = x'' sin th - h th'^2 + g cos th,
 * so gravity alone gives the pitch once the vehicle's own accelerations are taken out:
 * th'' from the gyro, x'' from the model and the torque that acted over the last period.
 * Without that, every wheel acceleration tilts the estimate (x''/g rad) and closes a loop
 * through the controller. */
/* atan2(y, x) for an angle near th (sine sn, cosine cs): th + atan(tan of the difference),
 * the atan by its series to t^9 while |t| < 0.125 (error < 2e-11); atan2f beyond, which
 * only a start-up transient needs. Basic float operations only, so the host and the AVR
 * give the same bits, and cheaper than atan2f on the AVR. */
static float angle_near(float y, float x, float th, float sn, float cs)
{
	const float num = y * cs - x * sn;
	const float den = x * cs + y * sn;
	if (den > 0.0f && fabsf(num) < 0.125f * den) {
		const float t = num / den;
		const float t2 = t * t;
		return th + t * (1.0f - t2 * (1.0f / 3.0f -
		                              t2 * (0.2f - t2 * (1.0f / 7.0f - t2 * (1.0f / 9.0f)))));
	}
	return atan2f(y, x);
}

static void estimate(hil_ctrl_t *c, const hil_sensor_t *s, float rate, float xdd, float thdd,
                     float sn, float cs)
{
	const hil_params_t *p = c->p;
	const hil_model_t *k = &c->k;
	const float fx = (float)s->acc_x * k->acc_scale;
	const float fz = (float)s->acc_z * k->acc_scale;
	/* Sum of both encoders in wrapping arithmetic, so the counters may overflow freely. */
	const uint32_t enc_sum = (uint32_t)s->enc_l + (uint32_t)s->enc_r;
	if (!c->started) {
		/* At power-up the vehicle stands still: the accelerometer alone gives the pitch.
		 * After a reset (a gap in the frames) it may be moving, when one uncompensated
		 * sample can be off by x''/g rad: the estimates carried over are better. */
		if (!c->have_pitch)
			c->pitch = atan2f(-fx, fz);
		c->have_pitch = 1;
	} else {
		const float h = p->acc_height;
		const float pitch_acc =
			angle_near(xdd * cs + h * thdd - fx, fz - xdd * sn + h * rate * rate, c->pitch, sn, cs);
		const float mean_rate = 0.5f * (rate + c->prev_rate);
		const int32_t d_sum = (int32_t)(enc_sum - c->prev_enc_sum);
		/* Encoders see the wheel relative to the body: wheel rate = relative + pitch rate. */
		const float wheel_rate = (float)d_sum * k->enc_scale + mean_rate;
		c->pitch = k->comp_a * (c->pitch + mean_rate * p->T) + (1.0f - k->comp_a) * pitch_acc;
		c->speed += p->speed_alpha * (p->r * wheel_rate - c->speed);
	}
	c->prev_enc_sum = enc_sum;
}

void hil_ctrl_step(hil_ctrl_t *c, const hil_sensor_t *s, hil_output_t *out)
{
	HIL_MARK(HIL_STAGE_TDC);
	const hil_params_t *p = c->p;
	const hil_model_t *k = &c->k;
	const float rate = (float)s->gyro * k->gyro_scale;
	float st[NS], k1[NS], sn, cs, fx_now, bx_now, f_now, b_now, f, b, fx, bx;
	trig_t anchor;
	float tau, i_cmd, v, duty, w;
	unsigned j;
	uint8_t flags = 0;
	const uint8_t use_tdc = p->mode == HIL_MODE_MPC_TDC;
	/* Over [k-1, k]: the torque that really acted (issued 1 + tdc_delay samples before k-1)
	 * and the pitch acceleration the gyro saw. */
	const float tau_acting = hist_at(c, 1u + p->tdc_delay);
	const float thdd_meas = c->started ? (rate - c->prev_rate) * k->inv_T : 0.0f;

	/* TDC estimate of the unknown pitch dynamics: measured pitch acceleration minus the
	 * model's answer to that torque. Kept in every mode (the estimator uses it); fed back
	 * into the torque only in mpc+tdc. */
	if (c->started >= 2u) {
		const float h_raw = thdd_meas - c->prev_f - c->prev_b * tau_acting;
		c->h_hat += p->tdc_alpha * (h_raw - c->h_hat);
		c->h_hat = clampf(c->h_hat, -p->h_max, p->h_max);
	}
	HIL_MARK(HIL_STAGE_ESTIMATOR);
	/* Axle acceleration over [k-1, k] from the model, with h_hat read as a torque on the body
	 * (which moves the axle by -m12/m11 of what it does to the pitch). The sine and cosine
	 * are the previous estimate's, from the last step. */
	const float xdd_model =
		c->started ? c->prev_fx + c->prev_bx * tau_acting - k->ml * c->cs / k->m11 * c->h_hat
				   : 0.0f;

	estimate(c, s, rate, xdd_model, thdd_meas, c->sn, c->cs);
	out->pitch = c->pitch;
	out->pitch_rate = rate;
	out->speed = c->speed;
	const float h = use_tdc ? p->tdc_gain * c->h_hat : 0.0f;

	HIL_MARK(HIL_STAGE_PREDICTOR);
	/* MPC: predict over the 1 + predict_delay periods until the new command acts. The
	 * torque acting over period j was issued predict_delay - j samples before k-1. The
	 * model at the estimated state is kept for the next step (TDC, estimator). */
	st[TH] = c->pitch;
	st[XD] = c->speed;
	st[THD] = rate;
	trig_at(&anchor, c->pitch);
	c->sn = anchor.sn;
	c->cs = anchor.cs;
	affine(k, st, anchor.sn, anchor.cs, &fx_now, &bx_now, &f_now, &b_now);
	for (j = 0; j <= p->predict_delay; j++) {
		const float tau_j = hist_at(c, p->predict_delay - j);
		if (j == 0) {
			k1[TH] = st[THD];
			k1[XD] = fx_now + bx_now * tau_j;
			k1[THD] = f_now + b_now * tau_j + h;
		} else {
			deriv(k, &anchor, st, tau_j, h, k1);
		}
		rk4(k, &anchor, st, k1, tau_j, h, p->T);
	}
	HIL_MARK(HIL_STAGE_UPPER);
	trig_near(&anchor, st[TH], &sn, &cs);
	affine(k, st, sn, cs, &fx, &bx, &f, &b);
	const float accel_des = -(p->k_pitch * st[TH] + p->k_rate * st[THD] + p->k_speed * st[XD]);
	const float inv_b = 1.0f / b;
	const float tau_mpc = (accel_des - f) * inv_b;
	tau = tau_mpc - h * inv_b;

	out->pred_pitch = st[TH];
	out->pred_rate = st[THD];
	out->pred_speed = st[XD];
	out->accel_des = accel_des;
	out->tau_mpc = tau_mpc;
	out->h_hat = c->h_hat;

	HIL_MARK(HIL_STAGE_MOTOR);
	if (p->mode == HIL_MODE_NONE || fabsf(c->pitch) > p->tilt_cutoff) {
		if (p->mode != HIL_MODE_NONE)
			flags |= HIL_FLAG_TILT_CUTOFF;
		tau = 0.0f;
		i_cmd = 0.0f;
		v = 0.0f;
		duty = 0.0f;
	} else {
		flags |= HIL_FLAG_BALANCING;
		/* Lower layer: torque -> current (limit) -> voltage (eq. 30) -> duty. */
		i_cmd = current_for_torque(c, 0.5f * tau);
		if (fabsf(i_cmd) > p->i_max) {
			i_cmd = clampf(i_cmd, -p->i_max, p->i_max);
			flags |= HIL_FLAG_SATURATED;
		}
		tau = 2.0f * torque_for_current(p, i_cmd);
		w = st[XD] * k->inv_r - st[THD]; /* motor speed relative to the body where tau acts */
		v = p->L * (i_cmd - c->i_prev) * k->inv_T + p->R * i_cmd;
		v += p->motor_type == HIL_MOTOR_SERIES ? p->K * fabsf(i_cmd) * w : p->Ke * w;
		duty = v * k->inv_v_bat;
		if (fabsf(duty) > 1.0f) {
			duty = clampf(duty, -1.0f, 1.0f);
			flags |= HIL_FLAG_SATURATED;
		}
	}
	HIL_MARK(HIL_STAGE_OUTPUT);
	c->i_prev = i_cmd;
	hist_push(c, tau);
	c->prev_fx = fx_now;
	c->prev_bx = bx_now;
	c->prev_f = f_now;
	c->prev_b = b_now;
	c->prev_rate = rate;
	if (c->started < 2u)
		c->started++;

	out->tau_cmd = tau;
	out->i_cmd = i_cmd;
	out->v_cmd = v;
	out->flags = flags;
	out->duty[0] = (int16_t)lroundf(duty * (float)HIL_DUTY_FULL_SCALE);
	out->duty[1] = out->duty[0];
	HIL_MARK(HIL_STAGE_END);
}

uint32_t hil_params_hash(const hil_params_t *p)
{
	const uint8_t *b = (const uint8_t *)p;
	uint32_t h = 2166136261ul;
	size_t i;
	for (i = 0; i < sizeof(*p); i++) {
		h ^= b[i];
		h *= 16777619ul;
	}
	return h;
}

void hil_core_abi(hil_core_abi_t *abi)
{
	abi->params = (uint16_t)sizeof(hil_params_t);
	abi->sensor = (uint16_t)sizeof(hil_sensor_t);
	abi->output = (uint16_t)sizeof(hil_output_t);
	abi->ctrl = (uint16_t)sizeof(hil_ctrl_t);
}
