/*
 * hil_qp.c - the horizon MPC's QP solver: projected fast gradient in fixed point.
 *
 * The QP (hil_qp_t in hil_core.h, docs/controller.md) is condensed offline, so a step only
 * forms the gradient's constant part from the predicted state (float, 4 multiply-adds a
 * block, rounded to Q27) and then iterates on int16 values with int32 sums: w+ = clip(M y -
 * q), y = w+ + beta (w+ - w). M = I - H/L is Q15 and the iterates Q12, so a product is Q27;
 * hil_bench.hmpc bounds every row's sum below 2^30 for the design it makes (|w| <= 1, |y| <=
 * 1 + 2 beta). All of it is integer arithmetic, written out with explicit rounding, so the
 * host and the AVR compute the same bits (gcc shifts a negative int32 arithmetically on
 * both).
 */
#include "hil_core.h"

#include <math.h>

#define Q15_HALF 16384l

/* acc += a b, int16 x int16 -> int32. The AVR build gives its own (avr/hil_fixed.h: the
 * hardware multiplier, 3.5x faster than avr-gcc's call); both are exact. */
#ifndef HIL_MAC16
#define HIL_MAC16(acc, a, b) ((acc) += (int32_t)(a) * (int32_t)(b))
#endif

/* acc + sum a[j] b[j] over j < n: the AVR build gives it as one assembly loop
 * (avr/hil_fixed.h); the C loop is for the host, and a fallback. */
#ifndef HIL_DOT16
static int32_t dot_c(int32_t acc, const int16_t *a, const int16_t *b, uint8_t n)
{
	while (n--)
		HIL_MAC16(acc, *a++, *b++);
	return acc;
}
#define HIL_DOT16(acc, a, b, n) dot_c((acc), (a), (b), (n))
#endif

/* v >> 15 for |v| < 2^30, as (2 v) >> 16: avr-gcc shifts by 15 in a loop of 15 steps, by
 * 16 by moving bytes (hil_bench.hmpc checks that a design keeps its sums below 2^30). */
static int32_t shr15(int32_t v)
{
	return (int32_t)((uint32_t)v << 1) >> 16;
}

static int32_t clamp32(int32_t v, int32_t lo, int32_t hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

/* The gradient's constant part over L, q = g s - c g1 (g and g1 come in Q27 units), in
 * Q27 split into its Q12 part (hi) and the 15 bits below (lo): the iterations take both,
 * so q is not rounded to the iterates' precision. Clamped to +-15 (in units): beyond
 * |M y| + 1 < 10 the clip decides alone. */
static void gradient_offset(const hil_qp_t *qp, const float s[3], float c, int32_t hi[],
                            int16_t lo[])
{
	const float bound = 15.0f * 134217728.0f; /* 15 x 2^27 */
	uint8_t i;
	for (i = 0; i < qp->blocks; i++) {
		const float v =
			qp->g[i][0] * s[0] + qp->g[i][1] * s[1] + qp->g[i][2] * s[2] - c * qp->g1[i];
		const int32_t q = (int32_t)lroundf(v > bound ? bound : (v < -bound ? -bound : v));
		hi[i] = q >> 15;
		lo[i] = (int16_t)(q & 0x7fff);
	}
}

/* The summed torque the motors can give at motor speed w (relative to the body), both
 * signs: the current limit, and the duty limit |V| <= v_bat of the steady voltage equation
 * (series: V = i (R + K w) for i > 0 and i (R - K w) for i < 0; pm: V = R i + Ke w), in the
 * QP's units (Q12 of qp.u_scale), rounded inwards: the plan never leaves the box. The
 * inductance's L di/dt is left to the lower layer's clip: it is one period's transient. */
void hil_qp_box(const hil_params_t *p, float w, int16_t *lo_q, int16_t *hi_q)
{
	const float scale = p->qp.inv_u_scale * (float)HIL_QP_ONE;
	float i_lo = -p->i_max, i_hi = p->i_max, lo, hi;
	if (p->motor_type == HIL_MOTOR_SERIES) {
		const float up = fabsf(p->R + p->K * w), down = fabsf(p->R - p->K * w);
		if (up * p->i_max > p->v_bat)
			i_hi = p->v_bat / up;
		if (down * p->i_max > p->v_bat)
			i_lo = -p->v_bat / down;
		lo = -2.0f * p->K * i_lo * i_lo;
		hi = 2.0f * p->K * i_hi * i_hi;
	} else {
		i_hi = (p->v_bat - p->Ke * w) / p->R;
		i_hi = i_hi > p->i_max ? p->i_max : (i_hi < -p->i_max ? -p->i_max : i_hi);
		i_lo = (-p->v_bat - p->Ke * w) / p->R;
		i_lo = i_lo > i_hi ? i_hi : (i_lo < -p->i_max ? -p->i_max : i_lo);
		lo = 2.0f * p->K * i_lo;
		hi = 2.0f * p->K * i_hi;
	}
	*lo_q = (int16_t)ceilf(lo * scale);
	*hi_q = (int16_t)floorf(hi * scale);
}

void hil_qp_warm_start(const hil_qp_t *qp, int16_t w[HIL_QP_MAX_BLOCKS])
{
	uint8_t i;
	for (i = 0; i < qp->blocks; i++) /* next[i] >= i: a forward copy reads no new value */
		w[i] = w[qp->next[i]];
}

/* Each row keeps what its last product had below the iterates' precision (rem, the low
 * 15 bits) and adds it to the next: without this error feedback the rounding would bias
 * the fixed point by up to L / mu half-LSBs along H's weakest direction (~6 N m here);
 * with it the bias averages out. A clipped row starts again from one half. */
void hil_qp_solve(const hil_qp_t *qp, const float s[3], float c, int16_t lo, int16_t hi,
                  uint8_t iterations, int16_t w[HIL_QP_MAX_BLOCKS])
{
	int32_t q_hi[HIL_QP_MAX_BLOCKS];
	int16_t q_lo[HIL_QP_MAX_BLOCKS], rem[HIL_QP_MAX_BLOCKS];
	int16_t y[HIL_QP_MAX_BLOCKS], next[HIL_QP_MAX_BLOCKS];
	const uint8_t n = qp->blocks;
	uint8_t it, i;
	gradient_offset(qp, s, c, q_hi, q_lo);
	for (i = 0; i < n; i++) {
		y[i] = w[i] = (int16_t)clamp32(w[i], lo, hi);
		rem[i] = (int16_t)Q15_HALF;
	}
	HIL_MARK(HIL_STAGE_FGM);
	for (it = 0; it < iterations; it++) {
		for (i = 0; i < n; i++) {
			const int32_t acc = HIL_DOT16((int32_t)rem[i] - q_lo[i], qp->m[i], y, n);
			const int32_t v = shr15(acc) - q_hi[i];
			if (v < lo || v > hi) {
				next[i] = v < lo ? lo : hi;
				rem[i] = (int16_t)Q15_HALF;
			} else {
				next[i] = (int16_t)v;
				rem[i] = (int16_t)(acc & 0x7fff);
			}
		}
		for (i = 0; i < n; i++) {
			int32_t step = Q15_HALF;
			HIL_MAC16(step, qp->beta, next[i] - w[i]);
			y[i] = (int16_t)(next[i] + shr15(step));
			w[i] = next[i];
		}
	}
}
