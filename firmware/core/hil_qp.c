/*
 * hil_qp.c - the horizon MPC's QP solver: projected fast gradient in fixed point.
 *
 * The QP (hil_qp_t in hil_core.h, docs/controller.md) is condensed and preconditioned
 * offline, so a step only forms the torque box at the motor speed and the gradient's
 * constant part from the predicted state, and then iterates on int16 values with int32
 * sums: w+ = clip(M y - q), y = w+ + beta (w+ - w). M = I - D^2 H / L is Q15 and the
 * iterates Q12, so a product is Q27; hil_bench.hmpc bounds every row's sum |M y| by 7 units
 * for the design it makes (|w| <= 1, |y| <= 1 + 2 beta), so that it fits int32 beside q. There is
 * no float: the QP and the box's constants come in fixed point from hil_bench.hmpc, and a step is
 * integer arithmetic written out with explicit rounding, so the host and the AVR compute the same
 * bits (gcc shifts a negative int32 arithmetically on both; no int64, whose multiply
 * avr-gcc makes slow).
 */
#include "hil_core.h"

#include <stddef.h>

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
/* An input's bound in its column's format (below 2^28): split at its 16th bit, the high
 * word is within +-2^12, so a row's four products stay below 2^29. */
#define IN_MAX ((int32_t)0x0fffffffl)
/* -q is clamped to +-Q_CLAMP units of u_scale, so that it fits Q27 beside M y. */
#define Q_CLAMP 8

static int32_t clamp32(int32_t v, int32_t lo, int32_t hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

static uint32_t abs32(int32_t v)
{
	return v < 0 ? (uint32_t)-v : (uint32_t)v;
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
 * largest term alone passes 32 units of u_scale, beyond where the clip decides alone). */
static int32_t scale_in(int32_t v, int8_t shift)
{
	if (shift < 0) { /* saturated first, so that the left shift stays within IN_MAX */
		const uint8_t n = (uint8_t)-shift;
		const int32_t lim = IN_MAX >> n;
		return (int32_t)((uint32_t)clamp32(v, -lim, lim) << n);
	}
	return clamp32(v >> shift, -IN_MAX, IN_MAX);
}

/* One row's state in the iterations: -q (Q27), the carried remainder and the iterate w
 * (8 bytes: the assembly's rows, avr/hil_fgm.c). */
typedef struct {
	int32_t q;
	int16_t rem;
	int16_t w;
} fgm_row_t;

/* The gradient's rows (GRAD_ROWS: the AVR build's assembly, avr/hil_fgm.c, which reads
 * this struct at fixed offsets: g 0, x 2, row 4, n 6). */
typedef struct {
	const int16_t *g; /* hil_qp_t.g: rows of INPUTS mantissas, contiguous */
	const int16_t *x; /* the inputs' high words, then their low 14 bits */
	fgm_row_t *row;
	uint8_t n;
} grad_args_t;

#ifdef HIL_GRAD_ROWS
typedef char grad_layout_check[offsetof(grad_args_t, n) == 6 ? 1 : -1];
#define grad_rows(a) HIL_GRAD_ROWS(a)
#else
/* v >> 15 (floor), as 2 (v >> 16) plus v's bit 15: avr-gcc shifts by 15 in a loop of 15
 * steps, by 16 by moving bytes. */
static int32_t shr15(int32_t v)
{
	return (int32_t)((uint32_t)(v >> 16) << 1) + (int32_t)((uint16_t)v >> 15);
}

/* Row i: A = g_i . x_hi, B = g_i . x_lo (|A| < 2^29, |B| < 2^31), q = A / 2 + B / 2^15 in
 * HIL_QP_Q_GRAD, clamped to +-Q_CLAMP units, stored as -q in Q27. */
static void grad_rows(const grad_args_t *a)
{
	const int32_t bound = (int32_t)Q_CLAMP << HIL_QP_Q_GRAD;
	const int16_t *g = a->g;
	fgm_row_t *r = a->row;
	uint8_t i;
	for (i = a->n; i; i--, g += INPUTS, r++) {
		const int32_t hi = HIL_DOT16((int32_t)0, g, a->x, INPUTS);
		const int32_t lo = HIL_DOT16((int32_t)0, g, a->x + INPUTS, INPUTS);
		const int32_t v = clamp32((hi >> 1) + shr15(lo), -bound, bound);
		r->q = (int32_t)((uint32_t)-v << (27 - HIL_QP_Q_GRAD));
	}
}
#endif

/* The gradient's constant part with its sign turned, -q = -D^2 (F s - c H 1) / L, in Q27
 * of u_scale, clamped to +-Q_CLAMP units (hil_bench.hmpc checks |M y| + 1 <= Q_CLAMP:
 * beyond it the clip decides alone). Each input is split at its 16th bit, x = x_hi 2^16 +
 * 4 x_lo + (2 bits dropped), so that a row is two int16 dot products: sum x g / 2^17 =
 * A / 2 + B / 2^15, in HIL_QP_Q_GRAD. */
static void gradient_offset(const hil_qp_t *qp, const int32_t s[3], int32_t c, fgm_row_t row[])
{
	int16_t x[2 * INPUTS];
	grad_args_t a;
	uint8_t i;
	for (i = 0; i < INPUTS; i++) {
		const int32_t v = scale_in(i < 3u ? s[i] : c, qp->shift[i]);
		x[i] = (int16_t)(v >> 16);
		x[INPUTS + i] = (int16_t)((uint16_t)v >> 2);
	}
	a.g = qp->g[0];
	a.x = x;
	a.row = row;
	a.n = qp->blocks;
	grad_rows(&a);
}

void hil_qp_warm_start(const hil_qp_t *qp, int16_t w[HIL_QP_MAX_BLOCKS])
{
	uint8_t i;
	for (i = 0; i < qp->blocks; i++) /* next[i] >= i: a forward copy reads no new value */
		w[i] = w[qp->next[i]];
}

/* The iterations (FGM: the AVR build's assembly, avr/hil_fgm.c, which reads this struct
 * at fixed offsets: m 0, y 2, row 4, lo 6, hi 8, beta 10, n 12, iterations 13, y_next 14,
 * and takes iterations, y and y_next as its scratch). */
typedef struct {
	const int16_t *m; /* M's first row (rows HIL_QP_MAX_BLOCKS apart) */
	int16_t *y;       /* the extrapolated iterate the rows read */
	fgm_row_t *row;
	int16_t lo, hi;
	int16_t beta;
	uint8_t n;
	uint8_t iterations;
	int16_t *y_next; /* the next extrapolated iterate (the other buffer) */
} fgm_args_t;

#ifdef HIL_FGM
/* the assembly's offsets (avr-gcc: 2-byte pointers, no padding) */
typedef char fgm_layout_check[(offsetof(fgm_args_t, y_next) == 14 && offsetof(fgm_row_t, w) == 6 &&
                               sizeof(fgm_row_t) == 8)
                                  ? 1
                                  : -1];
#define fgm(a) HIL_FGM(a)
#else
/* v >> 15 where that fits an int16, in 16-bit operations only. */
static int16_t shr15_16(int32_t v)
{
	return (int16_t)(((uint16_t)(v >> 16) << 1) | ((uint16_t)v >> 15));
}

/* Each row keeps what its last product had below the iterates' precision (rem, the low
 * 15 bits) and adds it to the next: without this error feedback the rounding would bias
 * the fixed point by up to L / mu half-LSBs along H's weakest direction (~6 N m here);
 * with it the bias averages out. A clipped row starts again from one half. v = acc >> 15
 * is below lo where acc < lo 2^15, above hi where acc >= (hi + 1) 2^15. Each row's
 * momentum is taken as soon as its w+ is known, into y_next (the rows after it still read
 * y); the last iteration needs none. |M y| + |q| + rem stays below 2^31 (|M y| <= 7
 * units, |q| <= 8, hil_bench.hmpc). */
static void fgm(fgm_args_t *a)
{
	const int32_t acc_lo = (int32_t)a->lo * 32768, acc_hi = ((int32_t)a->hi + 1) * 32768;
	while (a->iterations) {
		const int16_t *m = a->m;
		fgm_row_t *r = a->row;
		int16_t *swap;
		uint8_t i;
		a->iterations--;
		for (i = 0; i < a->n; i++, m += HIL_QP_MAX_BLOCKS, r++) {
			const int32_t acc = HIL_DOT16(r->q + r->rem, m, a->y, a->n);
			int16_t next;
			if (acc < acc_lo || acc >= acc_hi) {
				next = acc < acc_lo ? a->lo : a->hi;
				r->rem = (int16_t)Q15_HALF;
			} else {
				next = shr15_16(acc);
				r->rem = (int16_t)(acc & 0x7fff);
			}
			if (a->iterations) {
				int32_t step = Q15_HALF;
				HIL_MAC16(step, a->beta, next - r->w);
				a->y_next[i] = (int16_t)(next + shr15_16(step));
			}
			r->w = next;
		}
		swap = a->y;
		a->y = a->y_next;
		a->y_next = swap;
	}
}
#endif

/* Each row's momentum is taken as soon as its w+ is known, into y_next (the rows after it
 * still read y), copied to y after the iteration. */
void hil_qp_solve(const hil_qp_t *qp, const int32_t s[3], int32_t c, int16_t lo, int16_t hi,
                  uint8_t iterations, int16_t w[HIL_QP_MAX_BLOCKS])
{
	fgm_row_t row[HIL_QP_MAX_BLOCKS];
	int16_t y[2][HIL_QP_MAX_BLOCKS];
	fgm_args_t a;
	uint8_t i;
	a.m = qp->m[0];
	a.y = y[0];
	a.y_next = y[1];
	a.row = row;
	a.lo = lo;
	a.hi = hi;
	a.beta = qp->beta;
	a.n = qp->blocks;
	a.iterations = iterations;
	if (a.n == 0u)
		return;
	gradient_offset(qp, s, c, row);
	for (i = 0; i < a.n; i++) {
		row[i].w = y[0][i] = (int16_t)clamp32(w[i], lo, hi);
		row[i].rem = (int16_t)Q15_HALF;
	}
	HIL_MARK(HIL_STAGE_FGM);
	fgm(&a);
	for (i = 0; i < a.n; i++)
		w[i] = row[i].w;
}
