/*
 * hil_ref.c - the float reference of the controller step, for tests on the host only: the
 * step as it was before the firmware's step went to fixed point (hil_core.c), with the
 * same stages, the same model constants (hil_model.c) and the same QP (hil_qp.c). Tests
 * compare the two along the paper's cases (tests/test_fixed.py, docs/firmware.md). The AVR
 * build does not compile this file.
 *
 * One step per sample k:
 *   1. estimator: pitch from gyro + accelerometer (complementary filter), axle speed from
 *      the encoders (which measure the wheel relative to the body) plus the gyro;
 *   2. TDC (lower layer): h_hat = measured pitch acceleration over [k-1, k] minus what the
 *      model says the torque that really acted then should have given;
 *   3. MPC (upper layer): predict the state at the sample where the new command will act,
 *      then choose the torque by inverse dynamics;
 *   4. motor inversion: torque -> current (eq. 28) -> voltage (eq. 30) -> PWM duty.
 */
#include "hil_ref.h"

#include <math.h>
#include <string.h>

static float clampf(float v, float lo, float hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

/* atan(t) for |t| <= 1, from basic operations: past tan(pi/8) by atan(t) = pi/4 +
 * atan((t - 1)/(t + 1)), then halved once more (atan r = 2 atan(r / (1 + sqrt(1 + r^2))))
 * to |r| < 0.2, where the series to r^11 is exact to float precision. */
static float atan_unit(float t)
{
	const float a = fabsf(t);
	float r = a, base = 0.0f;
	if (a > 0.41421356f) {
		r = (a - 1.0f) / (a + 1.0f);
		base = 0.25f * HIL_PI;
	}
	r = r / (1.0f + sqrtf(1.0f + r * r));
	const float r2 = r * r;
	const float series =
		r *
		(1.0f - r2 * (1.0f / 3.0f -
	                  r2 * (0.2f - r2 * (1.0f / 7.0f - r2 * (1.0f / 9.0f - r2 * (1.0f / 11.0f))))));
	const float v = base + 2.0f * series;
	return t < 0.0f ? -v : v;
}

/* atan2(y, x) from atan_unit: the same bits on every target. */
static float atan2_(float y, float x)
{
	if (fabsf(y) <= fabsf(x)) {
		if (x == 0.0f)
			return 0.0f; /* y = x = 0 */
		const float v = atan_unit(y / x);
		return x > 0.0f ? v : (y < 0.0f ? v - HIL_PI : v + HIL_PI);
	}
	return (y > 0.0f ? 0.5f * HIL_PI : -0.5f * HIL_PI) - atan_unit(x / y);
}

/* ln y for y > 0 from basic operations and the exact split into mantissa and exponent
 * (frexpf): y = m 2^n with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh z, z = (m-1)/(m+1),
 * |z| < 0.172, the series to z^9 (error < 1e-8). */
static float log_(float y)
{
	int n;
	float m = frexpf(y, &n);
	if (m < 0.70710678f) {
		m *= 2.0f;
		n--;
	}
	const float z = (m - 1.0f) / (m + 1.0f), z2 = z * z;
	const float atanh =
		z * (1.0f + z2 * (1.0f / 3.0f + z2 * (0.2f + z2 * (1.0f / 7.0f + z2 * (1.0f / 9.0f)))));
	return (float)n * 0.693147181f + 2.0f * atanh;
}

/* Torque commanded `age` samples before the newest entry (age 0 = command of sample k-1). */
static float hist_at(const hil_ref_t *c, unsigned age)
{
	unsigned idx = (c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN;
	return c->tau_hist[idx];
}

static void hist_push(hil_ref_t *c, float tau)
{
	c->hist_head = (uint8_t)((c->hist_head + 1u) % HIL_HIST_LEN);
	c->tau_hist[c->hist_head] = tau;
}

void hil_ref_init(hil_ref_t *c, const hil_params_t *p)
{
	c->p = p;
	hil_model_init(&c->k, p);
	c->have_pitch = 0;
	c->pitch = 0.0f;
	c->speed = 0.0f;
	c->sn = 0.0f;
	c->cs = 1.0f;
	hil_ref_reset(c);
}

void hil_ref_reset(hil_ref_t *c)
{
	/* the history, all of it zero (0.0f is all zero bits) */
	memset(&c->started, 0, sizeof(*c) - offsetof(hil_ref_t, started));
}

/* Summed torque of both wheels -> current demand per wheel (the caller clips it). */
static float current_for_torque(const hil_ref_t *c, float tau)
{
	float i;
	if (c->p->motor_type == HIL_MOTOR_SERIES) {
		i = sqrtf(fabsf(tau) * c->k.inv_2K); /* eq. 28: tau_w = K i^2, sign by field reversal */
		if (tau < 0.0f)
			i = -i;
	} else {
		i = tau * c->k.inv_2K;
	}
	return i;
}

/* Current per wheel -> summed torque of both wheels. */
static float torque_for_current(const hil_ref_t *c, float i)
{
	return c->p->motor_type == HIL_MOTOR_SERIES ? c->k.K2 * i * fabsf(i) : c->k.K2 * i;
}

/* x 2^Q (scale) rounded: the float step's values in the QP's formats (HIL_QP_Q_*). */
static int32_t qp_fixed(float x, float scale)
{
	return (int32_t)lroundf(x * scale);
}

/* The horizon MPC (upper layer of the hmpc modes): the plan of total summed torques (the
 * upper layer's plus TDC's share tdc [N m]) over the horizon from the predicted state st,
 * within the motors' limits at the predicted motor speed; the upper layer's torque is the
 * first block's minus TDC's share. The QP is the core's (integer) one. */
static float horizon_mpc(hil_ref_t *c, const float st[NS], float tdc)
{
	const hil_qp_t *qp = &c->p->qp;
	int32_t s[NS], tdc_q;
	int16_t lo_q, hi_q;
	unsigned i;
	if (qp->blocks == 0u)
		return 0.0f;
	for (i = 0; i < NS; i++)
		s[i] = qp_fixed(st[i], i == TH ? 268435456.0f : 16777216.0f);
	tdc_q = qp_fixed(tdc, 65536.0f);
	hil_qp_box(qp, qp_fixed(st[XD] * c->k.inv_r - st[THD], 16777216.0f), &lo_q, &hi_q);
	hil_qp_warm_start(qp, c->plan);
	hil_qp_solve(qp, s, tdc_q, lo_q, hi_q, qp->iterations, c->plan);
	return (float)(hil_qp_torque(qp, c->plan) - tdc_q) * (1.0f / 65536.0f);
}

/* Estimator. The accelerometer reads specific force in body axes,
 *   f_x = x'' cos th + h th'' - g sin th,   f_z = x'' sin th - h th'^2 + g cos th,
 * so gravity alone gives the pitch once the vehicle's own accelerations are taken out:
 * th'' from the gyro, x'' from the model and the torque that acted over the last period.
 * Without that, every wheel acceleration tilts the estimate (x''/g rad) and closes a loop
 * through the controller. */
/* How far the angle of (x, y) is from th (sine sn, cosine cs): the atan of the tangent of
 * the difference, which is the tangent itself while |t| < 0.125 (error t^3 / 3, of which
 * the complementary filter keeps T / comp_tau, 1 %: 6e-6 rad a sample at the bound, 4e-10
 * for the usual |t| < 0.005); atan2_ beyond, which only a start-up transient needs. */
static float angle_from(float y, float x, float th, float sn, float cs)
{
	const float num = y * cs - x * sn;
	const float den = x * cs + y * sn;
	if (den > 0.0f && fabsf(num) < 0.125f * den)
		return num / den;
	return atan2_(y, x) - th;
}

/* The accelerometer's pitch at power-up, when the vehicle stands still but may already be
 * falling: the kinematic estimator scales it by the upright model's ratio of true to
 * apparent tilt with no motor torque (the motors start without current). */
static float initial_pitch(const hil_ref_t *c, float fx, float fz)
{
	const float pitch = atan2_(-fx, fz);
	return c->p->est_kind == HIL_EST_KINEMATIC ? pitch * c->k.tilt_gain : pitch;
}

/* A raw accelerometer value at the part's full scale: its specific force is unknown. */
static uint8_t acc_saturated(const hil_sensor_t *s)
{
	return s->acc_x >= INT16_MAX || s->acc_x <= INT16_MIN || s->acc_z >= INT16_MAX ||
	       s->acc_z <= INT16_MIN;
}

/* The kinematic estimator's correction over [k-1, k] (docs/controller.md): the mean of the
 * two samples' specific force against what the vehicle's measured motion gives there, the
 * axle's acceleration from the encoders and gyro (x'' = the axle speed's difference), the
 * body's h th'' and h th'^2 from the gyro, at the middle of the period. A push moves the
 * axle, so the encoders see the acceleration the model cannot know. The per-sample
 * innovation carries the encoders' quantisation (a count of the axle speed's difference is
 * 3 m/s^2 at 100 Hz), which cancels over samples: it is used linearly (the tangent, no
 * arctangent) and low-passed, and the low-passed innovation is gated; after est_recover
 * samples outside the gate it is let in again until it is back inside, so a real tilt is
 * never ignored for long. */
static float kinematic_correction(hil_ref_t *c, const hil_sensor_t *s, float fx, float fz,
                                  float mean_rate, float thdd)
{
	const hil_params_t *p = c->p;
	const uint8_t sat = acc_saturated(s);
	const uint8_t usable = c->started >= 2u && !sat && !c->acc_sat;
	float correction = 0.0f;
	if (usable) {
		const float sn = c->sn, cs = c->cs, h = p->acc_height;
		const float xdd = (c->axle - c->axle_prev) * c->k.inv_T;
		const float ax = 0.5f * (fx + c->prev_ax), az = 0.5f * (fz + c->prev_az);
		const float y = xdd * cs + h * thdd - ax;                  /* g sin of the period's pitch */
		const float x = az - xdd * sn + h * mean_rate * mean_rate; /* g cos of it */
		const float den = x * cs + y * sn;
		if (den > 0.0f) {
			const float nu = (y * cs - x * sn) / den - 0.5f * p->T * mean_rate;
			c->innov += p->innov_alpha * (nu - c->innov);
			if (fabsf(c->innov) <= p->est_gate) {
				c->rejected = 0;
				correction = c->k.comp_b * c->innov;
			} else if (c->rejected >= p->est_recover) {
				correction = c->k.comp_b * c->innov; /* recovering */
			} else {
				c->rejected++;
			}
		}
	}
	c->acc_sat = sat;
	return correction;
}

static void estimate(hil_ref_t *c, const hil_sensor_t *s, float rate, float xdd, float thdd,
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
			c->pitch = initial_pitch(c, fx, fz);
		c->have_pitch = 1;
		c->w_meas = 0.0f;
		c->acc_sat = acc_saturated(s);
	} else {
		const float mean_rate = 0.5f * (rate + c->prev_rate);
		const int32_t d_sum = (int32_t)(enc_sum - c->prev_enc_sum);
		/* Encoders see the wheel relative to the body: wheel rate = relative + pitch rate. */
		c->w_meas = (float)d_sum * k->enc_scale;
		const float wheel_rate = c->w_meas + mean_rate;
		c->axle_prev = c->axle;
		c->axle = p->r * wheel_rate;
		if (p->est_kind == HIL_EST_KINEMATIC) {
			c->pitch += p->T * mean_rate + kinematic_correction(c, s, fx, fz, mean_rate, thdd);
		} else {
			const float h = p->acc_height;
			/* the accelerometer's pitch minus the estimate */
			const float innovation = angle_from(xdd * cs + h * thdd - fx,
			                                    fz - xdd * sn + h * rate * rate, c->pitch, sn, cs);
			/* a (pitch + T rate) + (1 - a) (pitch + innovation) */
			c->pitch += k->comp_aT * mean_rate + k->comp_b * innovation;
		}
		c->speed += p->speed_alpha * (p->r * wheel_rate - c->speed);
	}
	c->prev_enc_sum = enc_sum;
	c->prev_ax = fx;
	c->prev_az = fz;
}

/* Motor-current observer (docs/controller.md). Over a period the voltage V and the motor
 * speed w are held, so L di/dt = V - a i is linear with a = R + K w (series motor, i > 0),
 * R - K w (i < 0; negative above w = R / K, where the current runs away: a generator), R
 * (pm motor, V less the EMF Ke w): i(T) = e i(0) + g V, e = exp(-a T / L), g = (1 - e) / a.
 * The coefficients of both branches at the speed of the last period, once a step. */
typedef struct {
	float e[2]; /* branch i > 0, i < 0 */
	float g[2];
	float a[2]; /* the branches' effective resistance [ohm] */
	float u_pm; /* pm motor: the EMF to take from V */
} motor_coef_t;

static float phi_(float x, float e)
{
	return fabsf(x) > 1e-3f ? (1.0f - e) / x : 1.0f - 0.5f * x;
}

static void motor_coef(const hil_ref_t *c, float w, motor_coef_t *m)
{
	const hil_params_t *p = c->p;
	const hil_model_t *k = &c->k;
	if (p->motor_type == HIL_MOTOR_SERIES) {
		const float kw = p->K * w;
		const float x_pos = (p->R + kw) * k->T_L, x_neg = (p->R - kw) * k->T_L;
		m->a[0] = p->R + kw;
		m->a[1] = p->R - kw;
		m->e[0] = hil_exp_neg_f(x_pos);
		/* exp(-x_pos) exp(-x_neg) = exp(-2 R T / L) */
		m->e[1] = k->e_rl * k->e_rl / m->e[0];
		if (fabsf(x_neg) > 1e-3f) {
			/* g = (1 - e) / a for both branches with one division */
			const float inv = 1.0f / (x_pos * x_neg);
			m->g[0] = (1.0f - m->e[0]) * x_neg * inv * k->T_L;
			m->g[1] = (1.0f - m->e[1]) * x_pos * inv * k->T_L;
		} else {
			m->g[0] = phi_(x_pos, m->e[0]) * k->T_L;
			m->g[1] = (1.0f - 0.5f * x_neg) * k->T_L;
		}
		m->u_pm = 0.0f;
	} else {
		m->e[0] = m->e[1] = k->e_rl;
		m->g[0] = m->g[1] = k->g_rl;
		m->u_pm = p->Ke * w;
		m->a[0] = m->a[1] = p->R;
	}
}

/* The current one period after i0 under the voltage v, within the driver's limit. A series
 * motor's current that crosses zero goes on in the other branch from the crossing, at the
 * fraction f of the period: `exact`, exp(-x f) = u / (u - a i0) on the first branch
 * (x = a T / L) and the rest from zero on the other, which above w = R / K runs away
 * (a < 0: an error in f grows by exp(|x|) a period); else f where the first branch's
 * solution, read linearly between its ends, meets zero and the rest as a share of the
 * period's coefficient, for the prediction over the committed voltages (the cycles). */
static float motor_propagate(const hil_ref_t *c, const motor_coef_t *m, float i0, float v,
                             uint8_t exact)
{
	const float i_max = c->p->i_max;
	const float u = v - m->u_pm;
	const unsigned b = i0 > 0.0f ? 0u : (i0 < 0.0f ? 1u : (u >= 0.0f ? 0u : 1u));
	float i1 = m->e[b] * i0 + m->g[b] * u;
	if (c->p->motor_type == HIL_MOTOR_SERIES && (b == 0u ? i1 < 0.0f : i1 > 0.0f)) {
		if (exact) {
			const float x = m->a[b] * c->k.T_L;
			float f = fabsf(x) > 1e-3f ? -log_(u / (u - m->a[b] * i0)) / x : -i0 / (u * c->k.T_L);
			f = clampf(f, 0.0f, 1.0f);
			const float x2 = m->a[1u - b] * c->k.T_L * (1.0f - f);
			i1 = u * c->k.T_L * (1.0f - f) * phi_(x2, hil_exp_neg_f(x2));
		} else {
			i1 = m->g[1u - b] * u * (1.0f - i0 / (i0 - i1));
		}
	}
	return clampf(i1, -i_max, i_max);
}

/* The observer's correction from the measured motion: the vehicle's horizontal momentum
 * m11 x' + M l cos(th) th' changes by (q1 + tau / r) T over a period (the x row of the
 * equations of motion, docs/model.md; a torque on the body, such as the rider's lean, does
 * not enter it), so r dp/T - r q1 is the motor torque that acted (and r F while a push acts).
 * Its difference from the observer's (the mean of both ends) corrects the torque at the
 * end by obs_gain of it. The encoders' quantisation makes that 32 N m a count. */
static float observer_correct(const hil_ref_t *c, float i_last, float rate)
{
	const hil_params_t *p = c->p;
	const hil_model_t *k = &c->k;
	const float i1 = c->i_obs;
	const float q1 = k->ml * c->sn * rate * rate - k->b_m_r * c->w_meas - k->b_w_r2 * c->axle;
	const float dp = k->m11 * (c->axle - c->axle_prev) + k->ml * c->cs * (rate - c->prev_rate);
	const float tau_obs = 0.5f * (torque_for_current(c, i_last) + torque_for_current(c, i1));
	const float err = p->r * (dp * k->inv_T - q1) - tau_obs;
	const float i = current_for_torque(c, torque_for_current(c, i1) + p->obs_gain * err);
	return clampf(i, -p->i_max, p->i_max);
}

/* The voltage that takes the current from i0 to i1 over a period: the branch's solution
 * inverted, in i0's branch when the current has to cross zero (which drives it across). */
static float motor_voltage(const motor_coef_t *m, float i0, float i1)
{
	const unsigned b = i0 > 0.0f ? 0u : (i0 < 0.0f ? 1u : (i1 >= 0.0f ? 0u : 1u));
	return (i1 - m->e[b] * i0) / m->g[b] + m->u_pm;
}

/* Voltage issued `age` samples before the newest entry (as hist_at). */
static float v_hist_at(const hil_ref_t *c, unsigned age)
{
	return c->v_hist[(c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN];
}

void hil_ref_step(hil_ref_t *c, const hil_sensor_t *s, hil_diag_t *out)
{
	if (c->p->mode == HIL_MODE_NONE) {
		/* No control, and no computing: duty 0 at once. The firmware built so answers as
		 * fast as the link allows, which is how the bench's own ceiling is measured. */
		memset(out, 0, sizeof(*out));
		return;
	}
	HIL_MARK(HIL_STAGE_TDC);
	const hil_params_t *p = c->p;
	const hil_model_t *k = &c->k;
	const float rate = (float)s->gyro * k->gyro_scale;
	float st[NS], s0[NS], d0[NS], fx_now, bx_now, f_now, b_now, f;
	float tau, i_cmd, v, duty, w;
	unsigned j;
	int i;
	uint8_t flags = 0;
	const uint8_t use_tdc = p->mode == HIL_MODE_MPC_TDC || p->mode == HIL_MODE_HMPC_TDC;
	/* Over [k-1, k]: the torque that really acted (issued 1 + tdc_delay samples before k-1)
	 * and the pitch acceleration the gyro saw. */
	const float tau_acting = hist_at(c, 1u + p->tdc_delay);
	const float thdd_meas = c->started ? (rate - c->prev_rate) * k->inv_T : 0.0f;

	/* TDC estimate of the unknown pitch dynamics: measured pitch acceleration minus the
	 * model's answer to that torque. Kept in both modes (the estimator uses it); fed back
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
		c->started ? c->prev_fx + c->prev_bx * tau_acting - k->ml_m11 * c->cs * c->h_hat : 0.0f;

	estimate(c, s, rate, xdd_model, thdd_meas, c->sn, c->cs);
	out->pitch = c->pitch;
	out->pitch_rate = rate;
	out->speed = c->speed;
	const float h = use_tdc ? p->tdc_gain * c->h_hat : 0.0f;

	HIL_MARK(HIL_STAGE_PREDICTOR);
	/* MPC: the state where the new command acts, 1 + predict_delay periods ahead, under the
	 * torques issued before (the one acting over period j was issued predict_delay - j
	 * samples before k-1): the nonlinear model's derivative at the estimate, carried over
	 * the horizon by the linear model's psi, and each later torque's change by gam. The
	 * model at the estimate is kept for the next step (TDC, estimator). */
	st[TH] = s0[TH] = c->pitch;
	st[XD] = s0[XD] = c->speed;
	st[THD] = s0[THD] = rate;
	hil_sincos_f(c->pitch, &c->sn, &c->cs);
	hil_model_at(k, s0, c->sn, c->cs, &fx_now, &bx_now, &f_now, &b_now);
	const float tau_0 = hist_at(c, p->predict_delay);
	d0[TH] = rate;
	d0[XD] = fx_now + bx_now * tau_0;
	d0[THD] = f_now + b_now * tau_0 + h;
	for (i = 0; i < NS; i++)
		st[i] += k->psi[i][TH] * d0[TH] + k->psi[i][XD] * d0[XD] + k->psi[i][THD] * d0[THD];
	for (j = 1; j <= p->predict_delay; j++) {
		const float dtau = hist_at(c, p->predict_delay - j) - tau_0;
		for (i = 0; i < NS; i++)
			st[i] += k->gam[j - 1u][i] * dtau;
	}
	HIL_MARK(HIL_STAGE_UPPER);
	/* theta'' = f + b tau at the predicted state: f carried from the estimate by the upright
	 * gradient (the state moves little in a horizon), b as at the estimate (it changes with
	 * cos theta only). */
	f = f_now + k->df[TH] * (st[TH] - s0[TH]) + k->df[XD] * (st[XD] - s0[XD]) +
	    k->df[THD] * (st[THD] - s0[THD]);
	const float inv_b = 1.0f / b_now;
	float tau_mpc, accel_des;
	if (p->mode == HIL_MODE_HMPC || p->mode == HIL_MODE_HMPC_TDC) {
		HIL_MARK(HIL_STAGE_QP);
		tau_mpc = horizon_mpc(c, st, -h * inv_b);
		accel_des = f + b_now * tau_mpc;
	} else {
		/* inverse dynamics: the torque that gives the desired pitch acceleration there */
		accel_des = -(p->k_pitch * st[TH] + p->k_rate * st[THD] + p->k_speed * st[XD]);
		tau_mpc = (accel_des - f) * inv_b;
	}
	tau = tau_mpc - h * inv_b;

	out->pred_pitch = st[TH];
	out->pred_rate = st[THD];
	out->pred_speed = st[XD];
	out->accel_des = accel_des;
	out->tau_mpc = tau_mpc;
	out->h_hat = c->h_hat;

	HIL_MARK(HIL_STAGE_MOTOR);
	/* The current observer over [k-1, k]: the voltage issued 1 + tdc_delay samples before
	 * k-1 acted then, at the motor speed the encoders measured. */
	motor_coef_t mc;
	const uint8_t observe = p->current_kind == HIL_CURRENT_OBSERVED;
	if (observe) { /* the observer's cycles only where it is used (the hmpc modes' budget) */
		motor_coef(c, c->w_meas, &mc);
		if (c->started) {
			const float i_last = c->i_obs;
			c->i_obs = motor_propagate(c, &mc, c->i_obs, v_hist_at(c, 1u + p->tdc_delay), 1u);
			/* Only where the open-loop model diverges, braking above |w| = R / K (a < 0 in
			 * the current's branch): elsewhere it converges by itself and the correction's
			 * quantisation (32 N m a count) would only add noise to small torques. */
			if (c->started >= 2u && c->i_obs != 0.0f && mc.a[c->i_obs > 0.0f ? 0 : 1] < 0.0f)
				c->i_obs = observer_correct(c, i_last, rate);
		}
	}
	out->i_obs = observe ? c->i_obs : NAN;
	if (fabsf(c->pitch) > p->tilt_cutoff) {
		flags |= HIL_FLAG_TILT_CUTOFF;
		tau = 0.0f;
		i_cmd = 0.0f;
		v = 0.0f;
		duty = 0.0f;
	} else {
		flags |= HIL_FLAG_BALANCING;
		/* Lower layer: torque -> current (limit) -> voltage (eq. 30) -> duty. */
		i_cmd = current_for_torque(c, tau);
		if (fabsf(i_cmd) > p->i_max) {
			i_cmd = clampf(i_cmd, -p->i_max, p->i_max);
			flags |= HIL_FLAG_SATURATED;
		}
		tau = torque_for_current(c, i_cmd);
		if (observe) {
			/* From the current the observer predicts when the new command starts acting,
			 * after the voltages already issued, to i_cmd by its end. */
			float i_start = c->i_obs;
			for (j = 0; j <= p->tdc_delay; j++)
				i_start = motor_propagate(c, &mc, i_start, v_hist_at(c, p->tdc_delay - j), 0u);
			v = motor_voltage(&mc, i_start, i_cmd);
		} else {
			w = st[XD] * k->inv_r - st[THD]; /* motor speed relative to the body where tau acts */
			v = k->L_T * (i_cmd - c->i_prev) + p->R * i_cmd;
			v += p->motor_type == HIL_MOTOR_SERIES ? p->K * fabsf(i_cmd) * w : p->Ke * w;
		}
		duty = v * k->inv_v_bat;
		if (fabsf(duty) > 1.0f) {
			duty = clampf(duty, -1.0f, 1.0f);
			flags |= HIL_FLAG_SATURATED;
		}
	}
	HIL_MARK(HIL_STAGE_OUTPUT);
	c->i_prev = i_cmd;
	hist_push(c, tau);
	const int16_t duty_q = (int16_t)lroundf(duty * (float)HIL_DUTY_FULL_SCALE);
	c->v_hist[c->hist_head] = (float)duty_q * k->v_scale; /* what the H-bridge will apply */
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
	out->duty[0] = duty_q;
	out->duty[1] = out->duty[0];
	HIL_MARK(HIL_STAGE_END);
}

uint16_t hil_ref_size(void)
{
	return (uint16_t)sizeof(hil_ref_t);
}
