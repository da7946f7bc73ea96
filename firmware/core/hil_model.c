/*
 * hil_model.c - the controller's model in float: the constants derived from the parameters
 * once (hil_model_init), the model linearised upright and its predictor, and the nonlinear
 * model at a state. The fixed-point step (hil_core.c) converts these constants to its
 * formats at init; the float reference of the step (ref/hil_ref.c, host tests only) and the
 * bindings' model functions use them as they are. Nothing here runs in the AVR's step.
 */
#include "hil_model.h"

#include <math.h>

/* sin and cos together, from basic float operations only: the host and the AVR give the
 * same bits (their libm sinf / cosf / atan2f differ in the last ones). Below 0.1 rad
 * (where the vehicle rides) Taylor series to x^5 / x^6, below 0.5 rad to x^7 / x^8, exact
 * to float precision; beyond, from the half angle (the tilt cutoff is 20 deg: only
 * start-up and a fallen vehicle get there). */
void hil_sincos_f(float x, float *sn, float *cs)
{
	const float x2 = x * x;
	if (fabsf(x) < 0.1f) {
		*sn = x * (1.0f - x2 * (1.0f / 6.0f) * (1.0f - x2 * (1.0f / 20.0f)));
		*cs = 1.0f - x2 * 0.5f * (1.0f - x2 * (1.0f / 12.0f) * (1.0f - x2 * (1.0f / 30.0f)));
	} else if (fabsf(x) < 0.5f) {
		/* multiplications by constant reciprocals: a float division costs 3.5 of them */
		*sn = x * (1.0f - x2 * (1.0f / 6.0f) *
		                      (1.0f - x2 * (1.0f / 20.0f) * (1.0f - x2 * (1.0f / 42.0f))));
		*cs = 1.0f - x2 * 0.5f *
		                 (1.0f - x2 * (1.0f / 12.0f) *
		                             (1.0f - x2 * (1.0f / 30.0f) * (1.0f - x2 * (1.0f / 56.0f))));
	} else {
		float s2, c2;
		hil_sincos_f(0.5f * x, &s2, &c2);
		*sn = 2.0f * s2 * c2;
		*cs = (c2 - s2) * (c2 + s2);
	}
}

/* e^-x for x >= -8 from basic operations, the same bits on every target: the (2, 2) Pade
 * approximant of e^(-x/4), squared twice (relative error 0.6 % at x = 4, 5 % at 6, where
 * e^-x is 0.0025 and the current's memory of its start negligible). Enough for a current
 * observer, and half the cycles of a series. */
float hil_exp_neg_f(float x)
{
	const float q = 0.25f * x, q2 = q * q * (1.0f / 12.0f);
	float e = (1.0f - 0.5f * q + q2) / (1.0f + 0.5f * q + q2);
	e *= e;
	return e * e;
}

static void linear_model(const hil_model_t *k, float a[NS][NS], float b[NS]);
static void predictor_init(hil_model_t *k, const hil_params_t *p);

void hil_model_init(hil_model_t *k, const hil_params_t *p)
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
	k->inv_2K = 0.5f / p->K;
	k->K2 = 2.0f * p->K;
	k->inv_v_bat = 1.0f / p->v_bat;
	k->inv_T = 1.0f / p->T;
	k->gyro_scale = (HIL_PI / 180.0f) / p->gyro_lsb_per_dps;
	k->acc_scale = 9.80665f / p->acc_lsb_per_g;
	k->enc_scale = 0.5f * (2.0f * HIL_PI / p->enc_cpr) * k->inv_T;
	k->ml_m11 = k->ml / k->m11;
	const float comp_a = p->comp_tau / (p->comp_tau + p->T); /* weight of the gyro path */
	k->comp_b = 1.0f - comp_a;
	k->comp_aT = comp_a * p->T;
	k->L_T = p->L * k->inv_T;
	k->T_L = p->T / p->L;
	k->v_scale = p->v_bat / (float)HIL_DUTY_FULL_SCALE;
	k->e_rl = hil_exp_neg_f(p->R * k->T_L);
	k->g_rl = (1.0f - k->e_rl) / p->R;
	predictor_init(k, p);
}

/* The model linearised upright at rest, in (theta, x', theta'):
 * ds/dt = A s + B tau (+ h in theta''). From forces() below: w = x'/r - theta',
 * q1 = -b_m_r w - b_w_r2 x', q2 = mgl theta + b_m w, m12 = M l. */
static void linear_model(const hil_model_t *k, float a[NS][NS], float b[NS])
{
	const float inv_det = 1.0f / (k->m11m22 - k->ml * k->ml);
	const float q1[NS] = {0.0f, -k->b_m_r * k->inv_r - k->b_w_r2, k->b_m_r};
	const float q2[NS] = {k->mgl, k->b_m * k->inv_r, -k->b_m};
	int i;
	for (i = 0; i < NS; i++) {
		a[TH][i] = i == THD ? 1.0f : 0.0f;
		a[XD][i] = (k->m22 * q1[i] - k->ml * q2[i]) * inv_det;
		a[THD][i] = (k->m11 * q2[i] - k->ml * q1[i]) * inv_det;
	}
	b[TH] = 0.0f;
	b[XD] = (k->m22_r + k->ml) * inv_det;
	b[THD] = -(k->ml * k->inv_r + k->m11) * inv_det;
}

/* psi(t) = sum_n A^n t^(n+1) / (n+1)!, so that the linear model gives
 * s(t) = s0 + psi(t) ds/dt(s0) under a constant torque. The series' terms shrink fast for
 * the horizons here (|A| t < 1); it stops when they are below float precision. */
static void psi_of(const float a[NS][NS], float t, float psi[NS][NS])
{
	float term[NS][NS], next[NS][NS];
	int n, i, j, m;
	for (i = 0; i < NS; i++)
		for (j = 0; j < NS; j++)
			psi[i][j] = term[i][j] = i == j ? t : 0.0f;
	for (n = 2; n < 40; n++) {
		float biggest = 0.0f;
		for (i = 0; i < NS; i++)
			for (j = 0; j < NS; j++) {
				float sum = 0.0f;
				for (m = 0; m < NS; m++)
					sum += term[i][m] * a[m][j];
				next[i][j] = sum * (t / (float)n);
				if (fabsf(next[i][j]) > biggest)
					biggest = fabsf(next[i][j]);
			}
		for (i = 0; i < NS; i++)
			for (j = 0; j < NS; j++)
				psi[i][j] += term[i][j] = next[i][j];
		if (biggest <= 1e-9f * t)
			break;
	}
}

/* psi over the horizon of 1 + predict_delay periods, and gam[j-1]: what the torque acting
 * over period j adds beyond tau_0, (psi((d+1-j) T) - psi((d-j) T)) B. Once, at init. */
static void predictor_init(hil_model_t *k, const hil_params_t *p)
{
	float a[NS][NS], b[NS], hi[NS][NS], lo[NS][NS];
	const unsigned d = p->predict_delay;
	unsigned j;
	int i, m;
	linear_model(k, a, b);
	psi_of(a, (float)(d + 1u) * p->T, k->psi);
	for (i = 0; i < NS; i++)
		k->df[i] = a[THD][i];
	k->tilt_gain = p->g / (p->g - a[XD][TH] - p->acc_height * a[THD][TH]);
	for (j = 0; j < HIL_MAX_DELAY; j++)
		for (i = 0; i < NS; i++)
			k->gam[j][i] = 0.0f;
	for (j = 1; j <= d && j <= HIL_MAX_DELAY; j++) {
		psi_of(a, (float)(d + 1u - j) * p->T, hi);
		psi_of(a, (float)(d - j) * p->T, lo);
		for (i = 0; i < NS; i++) {
			float sum = 0.0f;
			for (m = 0; m < NS; m++)
				sum += (hi[i][m] - lo[i][m]) * b[m];
			k->gam[j - 1u][i] = sum;
		}
	}
}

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
void hil_model_at(const hil_model_t *k, const float s[NS], float sn, float cs, float *fx, float *bx,
                  float *f, float *b)
{
	float q1, q2, m12, inv_det;
	forces(k, s, sn, cs, &q1, &q2, &m12, &inv_det);
	*fx = (k->m22 * q1 - m12 * q2) * inv_det;
	*f = (k->m11 * q2 - m12 * q1) * inv_det;
	*bx = (k->m22_r + m12) * inv_det;
	*b = -(m12 * k->inv_r + k->m11) * inv_det;
}

void hil_model_linear(const hil_params_t *p, float a[3][3], float b[3])
{
	hil_model_t k;
	hil_model_init(&k, p);
	linear_model(&k, a, b);
}

void hil_model_affine(const hil_params_t *p, const float s[4], float *fx, float *bx, float *f,
                      float *b)
{
	hil_model_t k;
	float sn, cs;
	const float st[NS] = {s[1], s[2], s[3]};
	hil_model_init(&k, p);
	hil_sincos_f(s[1], &sn, &cs);
	hil_model_at(&k, st, sn, cs, fx, bx, f, b);
}
