/*
 * hil_core.c - the hierarchical TWPTR controller (see hil_core.h and docs/controller.md),
 * in fixed point (docs/firmware.md, "Fixed point").
 *
 * One step per sample k:
 *   1. estimator: pitch from gyro + accelerometer (complementary filter), axle speed from
 *      the encoders (which measure the wheel relative to the body) plus the gyro;
 *   2. TDC (lower layer): h_hat = measured pitch acceleration over [k-1, k] minus what the
 *      model says the torque that really acted then should have given;
 *   3. MPC (upper layer): predict the state at the sample where the new command will act,
 *      over the torques already committed (the nonlinear model's derivative now, carried
 *      over the horizon by the model discretised at T), then choose the torque by inverse
 *      dynamics so that the pitch acceleration there follows the desired closed-loop law;
 *   4. motor inversion: torque -> current (eq. 28) -> voltage (eq. 30) -> PWM duty.
 *
 * The step is integer arithmetic only: the AVR has no floating point, and avr-libc's soft
 * float costs ~130 cycles a multiplication and ~450 a division, against ~110 and ~600 for
 * the 32-bit fixed-point ones here (hil_fx.h) and 4 for an addition. Each quantity has a
 * format (Q, hil_core.h's HIL_Q_* and the Q* below); each constant is converted once, at
 * init, from the float model (hil_model.c) into the format its products need, named in
 * its comment. The same integer code runs on the host, so SIL and HIL give the same bits;
 * ref/hil_ref.c is the float step it is tested against (host only).
 */
#include "hil_core.h"

#include <math.h>
#include <string.h>

#include "hil_fx.h"
#include "hil_model.h"

/* hil_params_hash() hashes the raw bytes: there must be no padding (the uint8 fields
 * come last, after the floats). */
typedef char hil_params_has_no_padding
	[(sizeof(hil_params_t) == offsetof(hil_params_t, current_kind) + 1u) ? 1 : -1];

/* Formats (Q) of the step's quantities: hil_core.h's, and these. */
#define QA     HIL_Q_ANGLE   /* pitch [rad] */
#define QW     HIL_Q_RATE    /* rates [rad/s], speeds [m/s] */
#define QACC   HIL_Q_ACCEL   /* accelerations */
#define QTQ    HIL_Q_TORQUE  /* torque [N m] */
#define QI     HIL_Q_CURRENT /* current [A] */
#define QU     HIL_Q_VOLTAGE /* voltage [V] */
#define QTR    24            /* sine, cosine, tangents of small angles */
#define QN     24            /* masses divided by S, lengths, gains, weights */
#define QF     24            /* forces divided by S [1/s^2 m or 1/s^2] */
#define QE     20            /* the observer's decay e and gain g [A/V] */
#define ONE(q) ((int32_t)1 << (q))

/* A small helper that serves two stages, compiled into each: a call and its register
 * shuffle would cost the step ~300 cycles. */
#if defined(__GNUC__)
#define INLINE static inline __attribute__((always_inline))
#else
#define INLINE static inline
#endif

/* v in format q, rounded, within int32 (init only). */
static int32_t q_of(float v, int q)
{
	const float x = ldexpf(v, q);
	if (x >= 2147483520.0f) /* the largest float below 2^31 */
		return INT32_MAX;
	if (x <= -2147483648.0f)
		return INT32_MIN;
	return (int32_t)lroundf(x);
}

/* num / den in format q, num and den in one format: both normalised (num to 31 bits, den
 * to 16), one 32 / 16-bit division (HIL_UDIV31_16), the quotient (15-16 significant bits, relative
 * error < 3.1e-5: enough for every ratio the step takes, whose models are coarser) shifted to q;
 * saturated where it does not fit, and den = 0 gives the saturated sign of num. */
static int32_t div_q(int32_t num, int32_t den, uint8_t q)
{
	const uint8_t neg = (uint8_t)((num < 0) != (den < 0));
	uint32_t n = num < 0 ? -(uint32_t)num : (uint32_t)num;
	uint32_t d = den < 0 ? -(uint32_t)den : (uint32_t)den;
	int8_t e = (int8_t)q; /* the result is n / d 2^e */
	if (n == 0u)
		return 0;
	if (d == 0u)
		return neg ? INT32_MIN : INT32_MAX;
	while (n < (1ul << 23)) { /* bytes first: avr-gcc shifts a long by 8 as a move */
		n <<= 8;
		e -= 8;
	}
	while (n < (1ul << 30)) {
		n <<= 1;
		e--;
	}
	while (d >= (1ul << 24)) {
		d >>= 8;
		e -= 8;
	}
	while (d >= (1ul << 16)) {
		d >>= 1;
		e--;
	}
	while (d < (1ul << 15)) {
		d <<= 1;
		e++;
	}
	uint32_t r = HIL_UDIV31_16(n, (uint16_t)d); /* in [2^14, 2^16) */
	if (e > 0) {
		if (e > 15 || r >= (1ul << (31 - e)))
			return neg ? INT32_MIN : INT32_MAX;
		r <<= e;
	} else {
		r = e < -31 ? 0u : r >> -e;
	}
	return neg ? -(int32_t)r : (int32_t)r;
}

/* floor(sqrt(x)) (the AVR build's is avr/hil_mul.S: the same digit-by-digit root). */
#ifdef HIL_ISQRT32
#define isqrt32 HIL_ISQRT32
#else
static uint16_t isqrt32(uint32_t x)
{
	uint32_t res = 0, bit = 1ul << 30;
	while (bit > x)
		bit >>= 2;
	while (bit) {
		if (x >= res + bit) {
			x -= res + bit;
			res = (res >> 1) + bit;
		} else {
			res >>= 1;
		}
		bit >>= 2;
	}
	return (uint16_t)res;
}
#endif

/* sqrt(x) of x in format q (even) in format q, x >= 0: x shifted up by an even count
 * first, so small values keep their bits. */
static int32_t sqrt_q(int32_t x, uint8_t q)
{
	uint32_t u = (uint32_t)x;
	uint8_t up = 0; /* pairs of bits x was shifted up */
	while (u < (1ul << 30) && up < q / 2u) {
		u <<= 2;
		up++;
	}
	int32_t r = isqrt32(u); /* format q/2 + up */
	const int8_t shift = (int8_t)(q / 2u) - (int8_t)up;
	return shift >= 0 ? r << shift : r >> -shift;
}

/* sin and cos (QTR) of x (QA): below 0.1 rad the Taylor series to x^3 and x^4 (error
 * < 1e-7), below 0.5 rad to x^5 and x^6 (error < 2e-6 at 0.5 rad, 1.3e-7 at the 20 deg tilt
 * cutoff); beyond, from the half angle (start-up and a fallen vehicle only). */
static void sincos_q(int32_t x, int32_t *sn, int32_t *cs)
{
	if (hil_abs32(x) < ONE(QA) / 10) { /* where the vehicle rides: to x^3 and x^4 (< 1e-7) */
		const int32_t x2 = FMUL(x, QA, x, QA, QTR);
		*sn = FMUL(x, QA, ONE(QTR) - FMUL(x2, QTR, ONE(QTR) / 6, QTR, QTR), QTR, QTR);
		*cs = ONE(QTR) -
		      FMUL(x2, QTR, ONE(QTR) / 2 - FMUL(x2, QTR, ONE(QTR) / 24, QTR, QTR), QTR, QTR);
	} else if (hil_abs32(x) < ONE(QA - 1)) {
		const int32_t x2 = FMUL(x, QA, x, QA, QTR);
		const int32_t s_in = ONE(QTR) / 6 - FMUL(x2, QTR, ONE(QTR) / 120, QTR, QTR);
		const int32_t c_in = ONE(QTR) / 24 - FMUL(x2, QTR, ONE(QTR) / 720, QTR, QTR);
		*sn = FMUL(x, QA, ONE(QTR) - FMUL(x2, QTR, s_in, QTR, QTR), QTR, QTR);
		*cs = ONE(QTR) - FMUL(x2, QTR, ONE(QTR) / 2 - FMUL(x2, QTR, c_in, QTR, QTR), QTR, QTR);
	} else {
		int32_t s2, c2;
		sincos_q(x >> 1, &s2, &c2);
		*sn = 2 * FMUL(s2, QTR, c2, QTR, QTR);
		*cs = FMUL(c2 - s2, QTR, c2 + s2, QTR, QTR);
	}
}

/* atan(t) in QTR for |t| <= 1 (QTR): past tan(pi/8) by atan(t) = pi/4 + atan((t - 1)/(t + 1)),
 * then the series to r^13 on |r| <= tan(pi/8) (error < 1.3e-7 rad). Start-up and a tilted
 * estimate's fallback only: the estimator's innovation is a tangent while it is small. */
static int32_t atan_unit(int32_t t)
{
	int32_t r = hil_abs32(t), base = 0, p = ONE(QTR) / 13;
	int8_t n;
	if (r > 6949350L) { /* tan(pi/8) */
		r = div_q(r - ONE(QTR), r + ONE(QTR), QTR);
		base = 13176795L; /* pi/4 */
	}
	const int32_t r2 = FMUL(r, QTR, r, QTR, QTR);
	for (n = 11; n >= 1; n -= 2) /* 1/n - r^2 (1/(n + 2) - ...) */
		p = ONE(QTR) / n - FMUL(p, QTR, r2, QTR, QTR);
	const int32_t v = base + FMUL(p, QTR, r, QTR, QTR);
	return t < 0 ? -v : v;
}

/* atan2(y, x) in QA, y and x in one format. */
#define PI_QA ((int32_t)843314857) /* pi in QA */

static int32_t atan2_q(int32_t y, int32_t x)
{
	if (hil_abs32(y) <= hil_abs32(x)) {
		if (x == 0)
			return 0; /* y = x = 0 */
		const int32_t v = atan_unit(div_q(y, x, QTR)) * ONE(QA - QTR);
		return x > 0 ? v : (y < 0 ? v - PI_QA : v + PI_QA);
	}
	return (y > 0 ? PI_QA / 2 : -PI_QA / 2) - atan_unit(div_q(x, y, QTR)) * ONE(QA - QTR);
}

/* e^-x (QE) of x (QTR): the (2, 2) Pade approximant of e^(-x/4), squared twice, as the
 * float model's (relative error 0.6 % at x = 4); x >= -7.5 (e^7.5 = 1808 < 2048): the
 * current observer's generator branch beyond that is a motor braking above 12 times R / K,
 * whose current runs to the limit within a period. */
static int32_t exp_neg_q(int32_t x)
{
	if (x < -(ONE(QTR) / 2) * 15)
		x = -(ONE(QTR) / 2) * 15;
	/* shifts, not divisions: avr-gcc -Os calls its 32-bit division for a constant */
	const int32_t q = x >> 3; /* x/4 / 2 */
	const int32_t q2 = FMUL(FMUL(x >> 2, QTR, x >> 2, QTR, QTR), QTR, ONE(QTR) / 12, QTR, QTR);
	int32_t e = div_q(ONE(QTR) - q + q2, ONE(QTR) + q + q2, QE);
	e = FMUL(e, QE, e, QE, QE);
	return FMUL(e, QE, e, QE, QE);
}

/* ln y (QTR) of y > 0 (QTR): y = m 2^n with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh z,
 * z = (m - 1) / (m + 1), the series to z^7 (error < 3e-8). */
static int32_t log_q(int32_t y)
{
	int8_t n = 0;
	while (y >= (int32_t)23726566) { /* sqrt(2) in QTR */
		y >>= 1;
		n++;
	}
	while (y < (int32_t)11863283) { /* sqrt(1/2) */
		y *= 2;
		n--;
	}
	const int32_t z = div_q(y - ONE(QTR), y + ONE(QTR), QTR);
	const int32_t z2 = FMUL(z, QTR, z, QTR, QTR);
	int32_t s = ONE(QTR) / 7;
	s = ONE(QTR) / 5 + FMUL(s, QTR, z2, QTR, QTR);
	s = ONE(QTR) / 3 + FMUL(s, QTR, z2, QTR, QTR);
	s = ONE(QTR) + FMUL(s, QTR, z2, QTR, QTR);
	return n * (int32_t)11629080 + 2 * FMUL(z, QTR, s, QTR, QTR); /* ln 2 in QTR */
}

void hil_fxk_init(hil_fxk_t *q, const hil_params_t *p)
{
	hil_model_t k;
	int i, j;
	hil_model_init(&k, p);
	const float inv_S = 1.0f / k.m22;
	static const int8_t q_st[NS] = {QA, QW, QW}, q_d[NS] = {QW, QACC, QACC};
	q->gyro = q_of(k.gyro_scale, 32);                         /* x (gyro << 8) >> 16 -> QW */
	q->acc = q_of(k.acc_scale, 28);                           /* x (acc << 8) >> 16 -> QACC */
	q->enc = q_of(k.enc_scale, 28);                           /* x (counts << 12) >> 16 -> QW */
	q->d_max = q_of(100.0f / k.enc_scale, 0);                 /* counts a period: 100 rad/s */
	q->inv_T = q_of(k.inv_T, 12);                             /* QW -> QACC */
	q->dr_max = q_of(ldexpf(1.0f, 30) / (float)q->inv_T, 16); /* keeps x inv_T < 2^30 */
	q->r = q_of(p->r, QN);
	q->inv_r = q_of(k.inv_r, QN);
	q->h = q_of(p->acc_height, QN);
	q->h_q20 = q_of(p->acc_height, 20); /* the same in Q20, with a Q16 rate^2 */
	q->comp_b = q_of(k.comp_b, 32);     /* Q20 innovation -> QA */
	q->comp_aT = q_of(k.comp_aT, 36);   /* QW -> QA */
	q->T = q_of(p->T, 36);
	q->half_T = q_of(0.5f * p->T, 28); /* QW -> QACC-format tangent */
	q->speed_alpha = q_of(p->speed_alpha, QN);
	q->tdc_alpha = q_of(p->tdc_alpha, QN);
	q->tdc_gain = q_of(p->tdc_gain, QN);
	q->innov_alpha = q_of(p->innov_alpha, QN);
	q->obs_gain = q_of(p->obs_gain, QN);
	q->h_max = q_of(p->h_max, QACC);
	q->tilt = q_of(p->tilt_cutoff, QA);
	q->gate = q_of(p->est_gate, 20);
	q->tilt_gain = q_of(k.tilt_gain, QN);
	q->m11 = q_of(k.m11 * inv_S, QN);
	q->m22_r = q_of(k.m22_r * inv_S, QN);
	q->ml = q_of(k.ml * inv_S, QN);
	q->ml_r = q_of(k.ml * k.inv_r * inv_S, QN);
	q->mgl = q_of(k.mgl * inv_S, QN);
	q->b_m = q_of(k.b_m * inv_S, QN);
	q->b_m_r = q_of(k.b_m_r * inv_S, QN);
	q->b_w_r2 = q_of(k.b_w_r2 * inv_S, QN);
	q->m11m22 = q_of(k.m11m22 * inv_S * inv_S, QN);
	q->ml_m11 = q_of(k.ml_m11, QN);
	q->inv_S = q_of(inv_S, 28); /* QN per N m -> Q24 per N m */
	q->S = q_of(k.m22, 12);
	for (i = 0; i < NS; i++)
		for (j = 0; j < NS; j++) /* QW or QACC derivative -> the state's format, >> 24 */
			q->psi[i][j] = q_of(k.psi[i][j], q_st[i] + 24 - q_d[j]);
	for (j = 0; j < HIL_MAX_DELAY; j++)
		for (i = 0; i < NS; i++) /* QTQ -> the state's format */
			q->gam[j][i] = q_of(k.gam[j][i], q_st[i] + 24 - QTQ);
	q->df[TH] = q_of(k.df[TH], 16); /* QA -> QACC */
	q->df[XD] = q_of(k.df[XD], 20); /* QW -> QACC */
	q->df[THD] = q_of(k.df[THD], 20);
	q->k_pitch = q_of(p->k_pitch, 16);
	q->k_rate = q_of(p->k_rate, 20);
	q->k_speed = q_of(p->k_speed, 20);
	q->inv_2K = q_of(k.inv_2K, QN); /* QTQ -> A^2 (series) or A (pm), Q16 */
	q->K2 = q_of(k.K2, QN);
	q->K = q_of(p->K, QN);
	q->Ke = q_of(p->Ke, 16); /* QW -> QU */
	q->R = q_of(p->R, QN);
	q->L_T = q_of(k.L_T, QN);
	q->T_L = q_of(k.T_L, 24); /* ohm (QN) -> the exponent (QTR) */
	q->duty_per_v = q_of((float)HIL_DUTY_FULL_SCALE * k.inv_v_bat, 16); /* QU -> Q8 duty */
	q->v_per_duty = q_of(k.v_scale, 32);                                /* (duty << 16) -> QU */
	q->i_max = q_of(p->i_max, QI);
	q->tau_sat = q_of(4.0f * k.K2 * p->i_max * p->i_max, QTQ); /* twice the limit's current */
	q->u_max = q_of(2.0f * p->v_bat, QU);
	q->e_rl = q_of(k.e_rl, QE);
	q->g_rl = q_of(k.g_rl, QE);
}

/* Torque commanded `age` samples before the newest entry (age 0 = command of sample k-1). */
static int32_t hist_at(const hil_ctrl_t *c, unsigned age)
{
	unsigned idx = (c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN;
	return c->tau_hist[idx];
}

/* Voltage issued `age` samples before the newest entry (as hist_at). */
static int32_t v_hist_at(const hil_ctrl_t *c, unsigned age)
{
	return c->v_hist[(c->hist_head + HIL_HIST_LEN - (age % HIL_HIST_LEN)) % HIL_HIST_LEN];
}

void hil_ctrl_init(hil_ctrl_t *c, const hil_params_t *p)
{
	hil_fxk_init(&c->k, p);
	hil_ctrl_start(c, p);
}

void hil_ctrl_start(hil_ctrl_t *c, const hil_params_t *p)
{
	c->p = p;
	c->have_pitch = 0;
	c->pitch = 0;
	c->speed = 0;
	c->sn = 0;
	c->cs = ONE(QTR);
	hil_ctrl_reset(c);
}

void hil_ctrl_reset(hil_ctrl_t *c)
{
	/* the history, all of it zero: no torque, no TDC estimate, no last sample; a gap in the
	 * frames stops the motors (failsafe), so the observed current is zero too */
	memset(&c->started, 0, sizeof(*c) - offsetof(hil_ctrl_t, started));
}

/* The model at the estimate (theta'' = f + b tau, x'' = fx + bx tau; docs/model.md), from
 * the mass matrix and forces divided by S, so that they are of order one. */
typedef struct {
	int32_t fx, f; /* QACC */
	int32_t bx, b; /* per N m, Q20 */
} model_t;

/* The generalised force on the axle without the motor torque, divided by S (QF): the
 * body's centripetal M l sin(th) th'^2 (rate2, Q16) less the friction of the wheel turning
 * at w relative to the body and of the axle rolling at speed. */
INLINE int32_t axle_force(const hil_fxk_t *k, int32_t sn, int32_t rate2, int32_t w, int32_t speed)
{
	return FMUL(FMUL(k->ml, QN, sn, QTR, QN), QN, rate2, 16, QF) - FMUL(k->b_m_r, QN, w, QW, QF) -
	       FMUL(k->b_w_r2, QN, speed, QW, QF);
}

static void model_at(const hil_fxk_t *k, int32_t speed, int32_t rate, int32_t rate2, int32_t sn,
                     int32_t cs, model_t *m)
{
	const int32_t w_rel = FMUL(speed, QW, k->inv_r, QN, QW) - rate; /* wheel rel. to body */
	const int32_t m12 = FMUL(k->ml, QN, cs, QTR, QN);
	const int32_t det = k->m11m22 - FMUL(m12, QN, m12, QN, QN);
	const int32_t inv_det = div_q(ONE(QN), det > 0 ? det : 1, QN);
	const int32_t q1 = axle_force(k, sn, rate2, w_rel, speed);
	const int32_t q2 = FMUL(k->mgl, QN, sn, QTR, QF) + FMUL(k->b_m, QN, w_rel, QW, QF);
	/* the forces over det first; m22 / S = 1 */
	const int32_t p1 = FMUL(q1, QF, inv_det, QN, QACC), p2 = FMUL(q2, QF, inv_det, QN, QACC);
	const int32_t ids = FMUL(inv_det, QN, k->inv_S, 28, 24); /* 1 / (det S) per N m */
	m->fx = p1 - FMUL(m12, QN, p2, QACC, QACC);
	m->f = FMUL(k->m11, QN, p2, QACC, QACC) - FMUL(m12, QN, p1, QACC, QACC);
	m->bx = FMUL(k->m22_r + m12, QN, ids, 24, 20);
	m->b = -FMUL(FMUL(k->ml_r, QN, cs, QTR, QN) + k->m11, QN, ids, 24, 20);
}

/* Summed torque of both wheels -> current demand per wheel (the caller clips it). */
static int32_t current_for_torque(const hil_ctrl_t *c, int32_t tau)
{
	const hil_fxk_t *k = &c->k;
	if (c->p->motor_type == HIL_MOTOR_SERIES) {
		/* eq. 28: tau_w = K i^2, sign by field reversal; beyond 4 i_max^2 the current is
		 * clipped anyway, and the square stays in its format */
		const int32_t sq = FMUL(hil_min32(hil_abs32(tau), k->tau_sat), QTQ, k->inv_2K, QN, 16);
		const int32_t i = sqrt_q(sq, 16);
		return tau < 0 ? -i : i;
	}
	return FMUL(tau, QTQ, k->inv_2K, QN, QI);
}

/* Current per wheel -> summed torque of both wheels. */
static int32_t torque_for_current(const hil_ctrl_t *c, int32_t i)
{
	const int32_t x = c->p->motor_type == HIL_MOTOR_SERIES ? FMUL(i, QI, hil_abs32(i), QI, QI) : i;
	return FMUL(c->k.K2, QN, x, QI, QTQ);
}

/* The horizon MPC (upper layer of the hmpc modes): the plan of total summed torques (the
 * upper layer's plus TDC's share tdc) over the horizon from the predicted state st, within
 * the motors' limits at the predicted motor speed; the upper layer's torque is the first
 * block's minus TDC's share. Warm-started from the last plan, shifted by a sample. */
static int32_t horizon_mpc(hil_ctrl_t *c, const int32_t st[NS], int32_t tdc)
{
	const hil_qp_t *qp = &c->p->qp;
	int16_t lo_q, hi_q;
	if (qp->blocks == 0u)
		return 0;
	hil_qp_box(qp, FMUL(st[XD], QW, c->k.inv_r, QN, QW) - st[THD], &lo_q, &hi_q);
	hil_qp_warm_start(qp, c->plan);
	hil_qp_solve(qp, st, tdc, lo_q, hi_q, qp->iterations, c->plan);
	return hil_qp_torque(qp, c->plan) - tdc;
}

/* Estimator. The accelerometer reads specific force in body axes,
 *   f_x = x'' cos th + h th'' - g sin th,   f_z = x'' sin th - h th'^2 + g cos th,
 * so gravity alone gives the pitch once the vehicle's own accelerations are taken out:
 * th'' from the gyro, x'' from the model and the torque that acted over the last period.
 * Without that, every wheel acceleration tilts the estimate (x''/g rad) and closes a loop
 * through the controller. */
/* How far the angle of (x, y) is from th (sine sn, cosine cs), QACC-format radians: the
 * tangent of the difference while |t| < 0.125 (error t^3 / 3, of which the filter keeps
 * T / comp_tau); the arctangent beyond, which only a start-up transient needs. */
/* The specific force (fx, fz) less the vehicle's own accelerations, the axle's x'' and the
 * body's th'' and th'^2 (r2, Q16) at the sensor's height: g sin and g cos (y, x) of the
 * pitch whose sine and cosine are sn and cs. */
INLINE void gravity(const hil_fxk_t *k, int32_t fx, int32_t fz, int32_t xdd, int32_t thdd,
                    int32_t r2, int32_t sn, int32_t cs, int32_t *y, int32_t *x)
{
	*y = FMUL(xdd, QACC, cs, QTR, QACC) + FMUL(k->h, QN, thdd, QACC, QACC) - fx;
	*x = fz - FMUL(xdd, QACC, sn, QTR, QACC) + FMUL(k->h_q20, 20, r2, 16, QACC);
}

/* (y, x) turned by -th (sine sn, cosine cs): its angle less th has the tangent num / den. */
INLINE void turned(int32_t y, int32_t x, int32_t sn, int32_t cs, int32_t *num, int32_t *den)
{
	*num = FMUL(y, QACC, cs, QTR, QACC) - FMUL(x, QACC, sn, QTR, QACC);
	*den = FMUL(x, QACC, cs, QTR, QACC) + FMUL(y, QACC, sn, QTR, QACC);
}

/* The axle's acceleration over [k-1, k] from the measured axle speeds (within +-2^30 of
 * QACC), for the kinematic estimator and the current observer. */
INLINE int32_t axle_accel(const hil_ctrl_t *c)
{
	const int32_t d = hil_clamp32(c->axle - c->axle_prev, -c->k.dr_max, c->k.dr_max);
	return FMUL(d, QW, c->k.inv_T, 12, QACC);
}

static int32_t angle_from(int32_t y, int32_t x, int32_t th, int32_t sn, int32_t cs)
{
	int32_t num, den;
	turned(y, x, sn, cs, &num, &den);
	if (den > 0 && hil_abs32(num) < den >> 3)
		return div_q(num, den, 20);
	return (atan2_q(y, x) - th) >> (QA - 20);
}

/* The accelerometer's pitch at power-up, when the vehicle stands still but may already be
 * falling: the kinematic estimator scales it by the upright model's ratio of true to
 * apparent tilt with no motor torque (the motors start without current). */
static int32_t initial_pitch(const hil_ctrl_t *c, int32_t fx, int32_t fz)
{
	const int32_t pitch = atan2_q(-fx, fz);
	return c->p->est_kind == HIL_EST_KINEMATIC ? FMUL(pitch, QA, c->k.tilt_gain, QN, QA) : pitch;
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
 * body's h th'' and h th'^2 from the gyro, at the middle of the period. The per-sample
 * innovation carries the encoders' quantisation, which cancels over samples: it is used
 * linearly (the tangent) and low-passed, and the low-passed innovation is gated; after
 * est_recover samples outside the gate it is let in again until it is back inside. */
static int32_t kinematic_correction(hil_ctrl_t *c, const hil_sensor_t *s, int32_t fx, int32_t fz,
                                    int32_t mean_rate, int32_t thdd)
{
	const hil_fxk_t *k = &c->k;
	const uint8_t sat = acc_saturated(s);
	const uint8_t usable = c->started >= 2u && !sat && !c->acc_sat;
	int32_t correction = 0;
	if (usable) {
		int32_t y, x, num, den;
		/* g sin and g cos of the period's pitch, from the mean of its two samples */
		gravity(k, (fx + c->prev_ax) >> 1, (fz + c->prev_az) >> 1, axle_accel(c), thdd,
		        FMUL(mean_rate, QW, mean_rate, QW, 16), c->sn, c->cs, &y, &x);
		turned(y, x, c->sn, c->cs, &num, &den);
		if (den > 0) {
			const int32_t nu = div_q(num, den, 20) - FMUL(k->half_T, 28, mean_rate, QW, 20);
			c->innov += FMUL(k->innov_alpha, QN, nu - c->innov, 20, 20);
			if (hil_abs32(c->innov) <= k->gate) {
				c->rejected = 0;
				correction = FMUL(c->innov, 20, k->comp_b, 32, QA);
			} else if (c->rejected >= c->p->est_recover) {
				correction = FMUL(c->innov, 20, k->comp_b, 32, QA); /* recovering */
			} else {
				c->rejected++;
			}
		}
	}
	c->acc_sat = sat;
	return correction;
}

static void estimate(hil_ctrl_t *c, const hil_sensor_t *s, int32_t rate, int32_t rate2, int32_t xdd,
                     int32_t thdd)
{
	const hil_params_t *p = c->p;
	const hil_fxk_t *k = &c->k;
	const int32_t fx = FMUL((int32_t)s->acc_x * 256, 8, k->acc, 28, QACC);
	const int32_t fz = FMUL((int32_t)s->acc_z * 256, 8, k->acc, 28, QACC);
	/* Sum of both encoders in wrapping arithmetic, so the counters may overflow freely. */
	const uint32_t enc_sum = (uint32_t)s->enc_l + (uint32_t)s->enc_r;
	if (!c->started) {
		/* At power-up the vehicle stands still: the accelerometer alone gives the pitch.
		 * After a reset (a gap in the frames) it may be moving, when one uncompensated
		 * sample can be off by x''/g rad: the estimates carried over are better. */
		if (!c->have_pitch)
			c->pitch = initial_pitch(c, fx, fz);
		c->have_pitch = 1;
		c->w_meas = 0;
		c->acc_sat = acc_saturated(s);
	} else {
		/* >> 1, not / 2: avr-gcc -Os calls its 32-bit division (~600 cycles) for that */
		const int32_t mean_rate = (rate + c->prev_rate) >> 1;
		const int32_t d_sum = (int32_t)(enc_sum - c->prev_enc_sum);
		/* Encoders see the wheel relative to the body: wheel rate = relative + pitch rate,
		 * within +-100 rad/s (20 m/s on a 0.2 m wheel), which QW holds. */
		c->w_meas = FMUL(hil_clamp32(d_sum, -k->d_max, k->d_max) * 4096, 12, k->enc, 28, QW);
		const int32_t wheel_rate = c->w_meas + mean_rate;
		c->axle_prev = c->axle;
		c->axle = FMUL(k->r, QN, wheel_rate, QW, QW);
		if (p->est_kind == HIL_EST_KINEMATIC) {
			c->pitch += FMUL(mean_rate, QW, k->T, 36, QA) +
			            kinematic_correction(c, s, fx, fz, mean_rate, thdd);
		} else {
			int32_t y, x;
			gravity(k, fx, fz, xdd, thdd, rate2, c->sn, c->cs, &y, &x);
			/* a (pitch + T rate) + (1 - a) (pitch + innovation) */
			c->pitch += FMUL(mean_rate, QW, k->comp_aT, 36, QA) +
			            FMUL(angle_from(y, x, c->pitch, c->sn, c->cs), 20, k->comp_b, 32, QA);
		}
		c->speed += FMUL(k->speed_alpha, QN, c->axle - c->speed, QW, QW);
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
	int32_t e[2]; /* branch i > 0, i < 0; QE */
	int32_t g[2]; /* A / V, QE */
	int32_t a[2]; /* the branches' effective resistance [ohm], QN */
	int32_t u_pm; /* pm motor: the EMF to take from V, QU */
} motor_coef_t;

/* (1 - e) / x, x (QTR) the exponent and e = exp(-x) (QE), in QE; its limit 1 - x / 2 near 0. */
static int32_t phi_q(int32_t x, int32_t e)
{
	if (hil_abs32(x) > ONE(QTR) / 1000)
		return div_q(ONE(QE) - e, x >> (QTR - QE), QE);
	return ONE(QE) - (x >> (QTR - QE + 1));
}

static void motor_coef(const hil_ctrl_t *c, int32_t w, motor_coef_t *m)
{
	const hil_fxk_t *k = &c->k;
	uint8_t b;
	if (c->p->motor_type == HIL_MOTOR_SERIES) {
		const int32_t kw = FMUL(k->K, QN, w, QW, QN);
		m->a[0] = k->R + kw;
		m->a[1] = k->R - kw;
		for (b = 0; b < 2u; b++) {
			const int32_t x = FMUL(m->a[b], QN, k->T_L, 24, QTR);
			m->e[b] = exp_neg_q(x);
			m->g[b] = FMUL(phi_q(x, m->e[b]), QE, k->T_L, 24, QE);
		}
		m->u_pm = 0;
	} else {
		m->e[0] = m->e[1] = k->e_rl;
		m->g[0] = m->g[1] = k->g_rl;
		m->u_pm = FMUL(k->Ke, 16, w, QW, QU);
		m->a[0] = m->a[1] = k->R;
	}
}

/* The current one period after i0 under the voltage v, within the driver's limit. A series
 * motor's current that crosses zero goes on in the other branch from the crossing, at the
 * fraction f of the period: `exact`, exp(-x f) = u / (u - a i0) on the first branch
 * (x = a T / L) and the rest from zero on the other; else f where the first branch's
 * solution, read linearly between its ends, meets zero and the rest as a share of the
 * period's coefficient, for the prediction over the committed voltages (the cycles). */
/* e i0 + g u in Q8 [A]: in the generator branch e reaches 1808 and g thousands of A/V, so
 * the products take a coarser format (4 mA) than QI, with i0 within the current limit and
 * u within twice the battery's voltage (the H-bridge gives at most v_bat). */
static int32_t branch_q8(const motor_coef_t *m, uint8_t b, int32_t i0, int32_t u,
                         const hil_fxk_t *k)
{
	return FMUL(m->e[b], QE, hil_clamp32(i0, -k->i_max, k->i_max), QI, 8) +
	       FMUL(m->g[b], QE, hil_clamp32(u, -k->u_max, k->u_max), QU, 8);
}

static int32_t motor_propagate(const hil_ctrl_t *c, const motor_coef_t *m, int32_t i0, int32_t v,
                               uint8_t exact)
{
	const hil_fxk_t *k = &c->k;
	const int32_t u = hil_clamp32(v - m->u_pm, -k->u_max, k->u_max);
	const int32_t lim = k->i_max >> 8; /* Q8 */
	const uint8_t b = i0 > 0 ? 0u : (i0 < 0 ? 1u : (u >= 0 ? 0u : 1u));
	int32_t i1 = hil_clamp32(branch_q8(m, b, i0, u, k), -lim, lim) * 256;
	if (c->p->motor_type == HIL_MOTOR_SERIES && (b == 0u ? i1 < 0 : i1 > 0)) {
		if (exact) {
			const int32_t x = FMUL(m->a[b], QN, k->T_L, 24, QTR);
			const int32_t uTL = FMUL(u, QU, k->T_L, 24, QI); /* u T / L, A */
			int32_t f;
			if (hil_abs32(x) > ONE(QTR) / 1000) {
				const int32_t ratio = div_q(u, u - FMUL(m->a[b], QN, i0, QI, QU), QTR);
				f = ratio > 0 ? div_q(-log_q(ratio), x, QTR) : ONE(QTR);
			} else {
				f = uTL != 0 ? div_q(-i0, uTL, QTR) : ONE(QTR);
			}
			f = hil_clamp32(f, 0, ONE(QTR));
			const int32_t rest = ONE(QTR) - f;
			const int32_t x2 = FMUL(FMUL(m->a[1u - b], QN, k->T_L, 24, QTR), QTR, rest, QTR, QTR);
			i1 = FMUL(FMUL(uTL, QI, rest, QTR, QI), QI, phi_q(x2, exp_neg_q(x2)), QE, 8);
		} else { /* Q8 as in branch_q8 */
			i1 = FMUL(FMUL(m->g[1u - b], QE, u, QU, 8), 8, ONE(QTR) - div_q(i0, i0 - i1, QTR), QTR,
			          8);
		}
		i1 = hil_clamp32(i1, -lim, lim) * 256;
	}
	return hil_clamp32(i1, -k->i_max, k->i_max);
}

/* The observer's correction from the measured motion: the vehicle's horizontal momentum
 * m11 x' + M l cos(th) th' changes by (q1 + tau / r) T over a period (the x row of the
 * equations of motion, docs/model.md; a torque on the body, such as the rider's lean, does
 * not enter it), so r dp/T - r q1 is the motor torque that acted (and r F while a push acts).
 * Its difference from the observer's (the mean of both ends) corrects the torque at the
 * end by obs_gain of it. The encoders' quantisation makes that 32 N m a count. In units
 * divided by S, as the model. */
static int32_t observer_correct(const hil_ctrl_t *c, int32_t i_last, int32_t thdd, int32_t rate2)
{
	const hil_fxk_t *k = &c->k;
	const int32_t i1 = c->i_obs;
	const int32_t q1 = axle_force(k, c->sn, rate2, c->w_meas, c->axle);
	const int32_t dp_T = FMUL(k->m11, QN, axle_accel(c), QACC, QACC) +
	                     FMUL(FMUL(k->ml, QN, c->cs, QTR, QN), QN, thdd, QACC, QACC);
	const int32_t tau_last = torque_for_current(c, i_last), tau1 = torque_for_current(c, i1);
	const int32_t tau_obs = (tau_last >> 1) + (tau1 >> 1);
	/* r (dp/T - q1) in N m: S r times the normalised force (in QACC) */
	const int32_t tau_meas =
		FMUL(FMUL(k->r, QN, dp_T - (q1 >> (QF - QACC)), QACC, QACC), QACC, k->S, 12, QTQ);
	const int32_t err = tau_meas - tau_obs;
	const int32_t i = current_for_torque(c, tau1 + FMUL(k->obs_gain, QN, err, QTQ, QTQ));
	return hil_clamp32(i, -k->i_max, k->i_max);
}

/* The voltage that takes the current from i0 to i1 over a period: the branch's solution
 * inverted, in i0's branch when the current has to cross zero (which drives it across). */
static int32_t motor_voltage(const motor_coef_t *m, int32_t i0, int32_t i1, const hil_fxk_t *k)
{
	const uint8_t b = i0 > 0 ? 0u : (i0 < 0 ? 1u : (i1 >= 0 ? 0u : 1u));
	const int32_t rest = (i1 >> 8) - branch_q8(m, b, i0, 0, k); /* Q8 */
	return hil_clamp32(div_q(rest, m->g[b], QU + QE - 8), -k->u_max, k->u_max) + m->u_pm;
}

/* The current the new command starts from and the voltage that takes it to i_cmd: the
 * observer's prediction over the voltages already issued, or eq. 30 from the last command
 * (w: the motor speed where tau acts). */
static int32_t lower_voltage(hil_ctrl_t *c, const motor_coef_t *mc, uint8_t observe, int32_t i_cmd,
                             int32_t w)
{
	const hil_fxk_t *k = &c->k;
	unsigned j;
	if (observe) {
		int32_t i_start = c->i_obs;
		for (j = 0; j <= c->p->tdc_delay; j++)
			i_start = motor_propagate(c, mc, i_start, v_hist_at(c, c->p->tdc_delay - j), 0u);
		return motor_voltage(mc, i_start, i_cmd, k);
	}
	int32_t v = FMUL(k->L_T, QN, i_cmd - c->i_prev, QI, QU) + FMUL(k->R, QN, i_cmd, QI, QU);
	if (c->p->motor_type == HIL_MOTOR_SERIES)
		v += FMUL(k->K, QN, FMUL(hil_abs32(i_cmd), QI, w, QW, QU), QU, QU);
	else
		v += FMUL(k->Ke, 16, w, QW, QU);
	return v;
}

void hil_ctrl_step(hil_ctrl_t *c, const hil_sensor_t *s, hil_output_t *out)
{
	if (c->p->mode == HIL_MODE_NONE) {
		/* No control, and no computing: duty 0 at once. The firmware built so answers as
		 * fast as the link allows, which is how the bench's own ceiling is measured. */
		memset(out, 0, sizeof(*out));
		out->i_obs = HIL_I_OBS_OFF;
		return;
	}
	HIL_MARK(HIL_STAGE_TDC);
	const hil_params_t *p = c->p;
	const hil_fxk_t *k = &c->k;
	const int32_t rate = FMUL((int32_t)s->gyro * 256, 8, k->gyro, 32, QW);
	int32_t st[NS], s0[NS], d0[NS], f, tau, i_cmd, v, duty8;
	model_t mod;
	unsigned j;
	int i;
	uint8_t flags = 0;
	const uint8_t use_tdc = p->mode == HIL_MODE_MPC_TDC || p->mode == HIL_MODE_HMPC_TDC;
	/* Over [k-1, k]: the torque that really acted (issued 1 + tdc_delay samples before k-1)
	 * and the pitch acceleration the gyro saw (within +-2^30 of its format). */
	const int32_t tau_acting = hist_at(c, 1u + p->tdc_delay);
	const int32_t thdd_meas =
		c->started
			? FMUL(hil_clamp32(rate - c->prev_rate, -k->dr_max, k->dr_max), QW, k->inv_T, 12, QACC)
			: 0;
	const int32_t rate2 = FMUL(rate, QW, rate, QW, 16); /* rate^2, Q16 */

	/* TDC estimate of the unknown pitch dynamics: measured pitch acceleration minus the
	 * model's answer to that torque. Kept in both modes (the estimator uses it); fed back
	 * into the torque only in mpc+tdc. */
	if (c->started >= 2u) {
		const int32_t h_raw = thdd_meas - c->prev_f - FMUL(c->prev_b, 20, tau_acting, QTQ, QACC);
		c->h_hat += FMUL(k->tdc_alpha, QN, h_raw - c->h_hat, QACC, QACC);
		c->h_hat = hil_clamp32(c->h_hat, -k->h_max, k->h_max);
	}
	HIL_MARK(HIL_STAGE_ESTIMATOR);
	/* Axle acceleration over [k-1, k] from the model, with h_hat read as a torque on the body
	 * (which moves the axle by -m12/m11 of what it does to the pitch). The sine and cosine
	 * are the previous estimate's, from the last step. */
	const int32_t xdd_model =
		c->started ? c->prev_fx + FMUL(c->prev_bx, 20, tau_acting, QTQ, QACC) -
						 FMUL(FMUL(k->ml_m11, QN, c->cs, QTR, QN), QN, c->h_hat, QACC, QACC)
				   : 0;

	estimate(c, s, rate, rate2, xdd_model, thdd_meas);
	out->pitch = c->pitch;
	out->pitch_rate = rate;
	out->speed = c->speed;
	const int32_t h = use_tdc ? FMUL(k->tdc_gain, QN, c->h_hat, QACC, QACC) : 0;

	HIL_MARK(HIL_STAGE_PREDICTOR);
	/* MPC: the state where the new command acts, 1 + predict_delay periods ahead, under the
	 * torques issued before (the one acting over period j was issued predict_delay - j
	 * samples before k-1): the nonlinear model's derivative at the estimate, carried over
	 * the horizon by the linear model's psi, and each later torque's change by gam. The
	 * model at the estimate is kept for the next step (TDC, estimator). */
	st[TH] = s0[TH] = c->pitch;
	st[XD] = s0[XD] = c->speed;
	st[THD] = s0[THD] = rate;
	sincos_q(c->pitch, &c->sn, &c->cs);
	model_at(k, c->speed, rate, rate2, c->sn, c->cs, &mod);
	const int32_t tau_0 = hist_at(c, p->predict_delay);
	d0[TH] = rate;
	d0[XD] = mod.fx + FMUL(mod.bx, 20, tau_0, QTQ, QACC);
	d0[THD] = mod.f + FMUL(mod.b, 20, tau_0, QTQ, QACC) + h;
	for (i = 0; i < NS; i++)
		st[i] += FMUL_S(k->psi[i][TH], d0[TH], 24) + FMUL_S(k->psi[i][XD], d0[XD], 24) +
		         FMUL_S(k->psi[i][THD], d0[THD], 24);
	for (j = 1; j <= p->predict_delay; j++) {
		const int32_t dtau = hist_at(c, p->predict_delay - j) - tau_0;
		for (i = 0; i < NS; i++)
			st[i] += FMUL_S(k->gam[j - 1u][i], dtau, 24);
	}
	HIL_MARK(HIL_STAGE_UPPER);
	/* theta'' = f + b tau at the predicted state: f carried from the estimate by the upright
	 * gradient (the state moves little in a horizon), b as at the estimate (it changes with
	 * cos theta only). -1/b in Q12, N m per rad/s^2. */
	f = mod.f + FMUL(k->df[TH], 16, st[TH] - s0[TH], QA, QACC) +
	    FMUL(k->df[XD], 20, st[XD] - s0[XD], QW, QACC) +
	    FMUL(k->df[THD], 20, st[THD] - s0[THD], QW, QACC);
	const int32_t neg_inv_b = div_q(-ONE(20), mod.b < 0 ? mod.b : -1, 12); /* -1/b */
	int32_t tau_mpc, accel_des;
	if (p->mode == HIL_MODE_HMPC || p->mode == HIL_MODE_HMPC_TDC) {
		HIL_MARK(HIL_STAGE_QP);
		tau_mpc = horizon_mpc(c, st, FMUL(h, QACC, neg_inv_b, 12, QTQ));
		accel_des = f + FMUL(mod.b, 20, tau_mpc, QTQ, QACC);
	} else {
		/* inverse dynamics: the torque that gives the desired pitch acceleration there */
		accel_des =
			-(FMUL(k->k_pitch, 16, st[TH], QA, QACC) + FMUL(k->k_rate, 20, st[THD], QW, QACC) +
		      FMUL(k->k_speed, 20, st[XD], QW, QACC));
		tau_mpc = FMUL(f - accel_des, QACC, neg_inv_b, 12, QTQ);
	}
	tau = tau_mpc + FMUL(h, QACC, neg_inv_b, 12, QTQ);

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
	if (observe) { /* the observer's cycles only where it is used */
		motor_coef(c, c->w_meas, &mc);
		if (c->started) {
			const int32_t i_last = c->i_obs;
			c->i_obs = motor_propagate(c, &mc, c->i_obs, v_hist_at(c, 1u + p->tdc_delay), 1u);
			/* Only where the open-loop model diverges, braking above |w| = R / K (a < 0 in
			 * the current's branch): elsewhere it converges by itself and the correction's
			 * quantisation (32 N m a count) would only add noise to small torques. */
			if (c->started >= 2u && c->i_obs != 0 && mc.a[c->i_obs > 0 ? 0 : 1] < 0)
				c->i_obs = observer_correct(c, i_last, thdd_meas, rate2);
		}
	}
	out->i_obs = observe ? c->i_obs : HIL_I_OBS_OFF;
	if (hil_abs32(c->pitch) > k->tilt) {
		flags |= HIL_FLAG_TILT_CUTOFF;
		tau = 0;
		i_cmd = 0;
		v = 0;
		duty8 = 0;
	} else {
		flags |= HIL_FLAG_BALANCING;
		/* Lower layer: torque -> current (limit) -> voltage (eq. 30) -> duty. */
		i_cmd = current_for_torque(c, tau);
		if (hil_abs32(i_cmd) > k->i_max) {
			i_cmd = hil_clamp32(i_cmd, -k->i_max, k->i_max);
			flags |= HIL_FLAG_SATURATED;
			tau = torque_for_current(c, i_cmd); /* else the current gives tau, to rounding */
		}
		/* motor speed relative to the body where tau acts */
		const int32_t w = FMUL(st[XD], QW, k->inv_r, QN, QW) - st[THD];
		v = lower_voltage(c, &mc, observe, i_cmd, w);
		/* the duty, Q8 of HIL_DUTY_FULL_SCALE: within +-2 v_bat first, so it fits */
		duty8 = FMUL(hil_clamp32(v, -k->u_max, k->u_max), QU, k->duty_per_v, 16, 8);
		if (hil_abs32(duty8) > HIL_DUTY_FULL_SCALE * (int32_t)256) {
			duty8 = hil_clamp32(duty8, -HIL_DUTY_FULL_SCALE * (int32_t)256,
			                    HIL_DUTY_FULL_SCALE * (int32_t)256);
			flags |= HIL_FLAG_SATURATED;
		}
	}
	HIL_MARK(HIL_STAGE_OUTPUT);
	c->i_prev = i_cmd;
	c->hist_head = (uint8_t)((c->hist_head + 1u) % HIL_HIST_LEN);
	c->tau_hist[c->hist_head] = tau;
	const int16_t duty_q = (int16_t)((duty8 + 128) >> 8);
	/* what the H-bridge will apply */
	c->v_hist[c->hist_head] = FMUL((int32_t)duty_q * (int32_t)65536, 16, k->v_per_duty, 32, QU);
	c->prev_fx = mod.fx;
	c->prev_bx = mod.bx;
	c->prev_f = mod.f;
	c->prev_b = mod.b;
	c->prev_rate = rate;
	if (c->started < 2u)
		c->started++;

	out->tau_cmd = tau;
	out->i_cmd = i_cmd;
	out->v_cmd = v;
	out->flags = flags;
	out->duty[0] = duty_q;
	out->duty[1] = duty_q;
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
