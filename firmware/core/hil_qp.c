/*
 * hil_qp.c - the horizon MPC's QP solver: projected fast gradient in fixed point.
 *
 * The QP (hil_qp_t in hil_core.h, docs/controller.md) is condensed and preconditioned
 * offline, so a step only forms the torque box at the motor speed and the gradient's
 * constant part from the predicted state, and then iterates on int16 values with int32
 * sums: w+ = clip(M y - q), y = w+ + beta (w+ - w). M = I - D^2 H / L is Q15 and the
 * iterates Q12, so a product is Q27; hil_bench.hmpc bounds every row's sum below 2^31 for
 * the design it makes (|w| <= 1, |y| <= 1 + 2 beta). There is no float: the QP and the
 * box's constants come in fixed point from hil_bench.hmpc, and a step is integer
 * arithmetic written out with explicit rounding, so the host and the AVR compute the same
 * bits (gcc shifts a negative int32 arithmetically on both; no int64, whose multiply
 * avr-gcc makes slow).
 */
#include "hil_core.h"

#define Q15_HALF ((int32_t)16384)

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

/* The gradient's inputs (pitch, axle speed, pitch rate, TDC's share). */
#define INPUTS 4u
/* An input's bound in its column's format (below 2^28): split into 14-bit halves, the
 * high one is within +-2^14, so a row's four products stay below 2^31. */
#define IN_MAX ((int32_t)0x0fffffffl)

static int32_t clamp32(int32_t v, int32_t lo, int32_t hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

static uint32_t abs32(int32_t v)
{
	return v < 0 ? (uint32_t)-v : (uint32_t)v;
}

/* v >> 15 (floor), as 2 (v >> 16) plus v's bit 15: avr-gcc shifts by 15 in a loop of 15
 * steps, by 16 by moving bytes. */
static int32_t shr15(int32_t v)
{
	return (int32_t)((uint32_t)(v >> 16) << 1) + (int32_t)((uint16_t)v >> 15);
}

/* floor(a b / 2^16) for b >= 0, exact: a's high word times b in the multiply-accumulate,
 * its low word (unsigned) times b in 32 bits. */
static int32_t mul_hi16(int32_t a, int16_t b)
{
	int32_t acc = (int32_t)(((uint32_t)(uint16_t)a * (uint16_t)b) >> 16);
	HIL_MAC16(acc, (int16_t)(a >> 16), b);
	return acc;
}

/* The largest summed torque the motors can give (Q12 of u_scale, rounded down) when k w is
 * within 3 of p (Q(k_sh + 12)): the current limit, and the duty limit |V| <= v_bat of the
 * steady voltage equation for a positive current. Series: V = i (R + K w), torque 2 K i^2,
 * so 4096 min(1, (a / |1 + k w|)^2), |1 + k w| taken at its largest and the ratio rounded
 * down; pm: V = R i + Ke w, torque 2 K i, so 4096 (a - k w), k w rounded up. */
static int16_t upper_limit(const hil_qp_t *qp, int32_t p)
{
	const int32_t dn = (p - 3) >> qp->k_sh, up = -((-3 - p) >> qp->k_sh); /* Q12 */
	if (qp->series) {
		const uint32_t d = abs32(HIL_QP_ONE + dn), u = abs32(HIL_QP_ONE + up);
		const uint32_t x = d > u ? d : u;
		uint16_t r;
		if (x <= (uint32_t)qp->a)
			return HIL_QP_ONE;
		r = (uint16_t)(((uint32_t)qp->a << 15) / x); /* Q15, below 2^15 */
		return (int16_t)(((uint32_t)r * r) >> 18);
	}
	return (int16_t)clamp32(qp->a - up, -HIL_QP_ONE, HIL_QP_ONE);
}

/* The box at motor speed w, both signs: a negative current is a positive one at -w (series:
 * V = i (R - K w); pm: -(R |i| + Ke (-w))), so lo(w) = -upper(-w); the pm motor's lo is at
 * most its hi. The inductance's L di/dt is left to the lower layer's clip: it is one
 * period's transient. p = k w within 3 (two floors and k's truncation). */
void hil_qp_box(const hil_qp_t *qp, int32_t w, int16_t *lo, int16_t *hi)
{
	const int32_t p = mul_hi16(w, qp->k_hi) + (mul_hi16(w, qp->k_lo) >> 15);
	*hi = upper_limit(qp, p);
	*lo = (int16_t)-upper_limit(qp, -p);
	if (*lo > *hi)
		*lo = *hi;
}

int32_t hil_qp_torque(const hil_qp_t *qp, const int16_t w[HIL_QP_MAX_BLOCKS])
{
	int32_t t = 0;
	HIL_MAC16(t, w[0], qp->u_q);
	return t >> qp->u_shift;
}

/* Input v in its column's format: shifted, saturated to +-IN_MAX (only where that input's
 * largest term alone passes 64 units of u_scale, far beyond where the clip decides). */
static int32_t scale_in(int32_t v, int8_t shift)
{
	if (shift < 0) { /* saturated first, so that the left shift stays within IN_MAX */
		const uint8_t n = (uint8_t)-shift;
		const int32_t lim = IN_MAX >> n;
		return (int32_t)((uint32_t)clamp32(v, -lim, lim) << n);
	}
	return clamp32(v >> shift, -IN_MAX, IN_MAX);
}

/* The gradient's constant part, q = D^2 (F s - c H 1) / L, in Q27 of u_scale split into
 * its Q12 part (hi) and the 15 bits below (lo): the iterations take both, so q is not
 * rounded to the iterates' precision. Each input is split into 14-bit halves, x = x_hi
 * 2^14 + x_lo, so that a row is two int16 dot products: sum x g / 2^15 = A / 2 + B / 2^15
 * in Q21 (|q| < 512 units: int32 holds it). */
static void gradient_offset(const hil_qp_t *qp, const int32_t s[3], int32_t c, int32_t hi[],
                            int16_t lo[])
{
	int16_t x_hi[INPUTS], x_lo[INPUTS];
	uint8_t i;
	for (i = 0; i < INPUTS; i++) {
		const int32_t v = scale_in(i < 3u ? s[i] : c, qp->shift[i]);
		x_hi[i] = (int16_t)(v >> 14);
		x_lo[i] = (int16_t)(v & 0x3fff);
	}
	for (i = 0; i < qp->blocks; i++) {
		const int32_t a = HIL_DOT16((int32_t)0, qp->g[i], x_hi, INPUTS);
		const int32_t b = HIL_DOT16((int32_t)0, qp->g[i], x_lo, INPUTS);
		const int32_t q = (a >> 1) + (b >> 15);
		hi[i] = q >> (HIL_QP_Q_GRAD - 12);
		lo[i] = (int16_t)((q & (((int32_t)1 << (HIL_QP_Q_GRAD - 12)) - 1)) << (27 - HIL_QP_Q_GRAD));
	}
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
 * with it the bias averages out. A clipped row starts again from one half. The last
 * iteration needs no momentum. */
void hil_qp_solve(const hil_qp_t *qp, const int32_t s[3], int32_t c, int16_t lo, int16_t hi,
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
		if (it + 1u == iterations) {
			for (i = 0; i < n; i++)
				w[i] = next[i];
			break;
		}
		for (i = 0; i < n; i++) {
			int32_t step = Q15_HALF;
			HIL_MAC16(step, qp->beta, next[i] - w[i]);
			y[i] = (int16_t)(next[i] + shr15(step));
			w[i] = next[i];
		}
	}
}
