/*
 * hil_fx.h - the fixed-point arithmetic of the controller step (hil_core.c, hil_qp.c).
 *
 * A value is an int32 v standing for v / 2^Q; each quantity has its Q (hil_core.h,
 * HIL_Q_*; constants: hil_core.c). FMUL(a, qa, b, qb, qo) is a b in Q qo, rounded towards
 * minus infinity, from the exact 64-bit product: on the host plain int64 arithmetic, on the
 * AVR three assembly routines for the shifts 16, 24 and 32 (avr/hil_mul.S; avr-gcc's own
 * code for the expression takes ~400 cycles), so both give the same bits. The formats are
 * compile-time constants, so the shift is resolved when compiling. gcc shifts a negative
 * int32 arithmetically on both targets.
 */
#ifndef HIL_FX_H
#define HIL_FX_H

#include <stdint.h>

#ifndef HIL_MUL16
#ifdef HIL_FX_CHECK
/* The sanitizer build (tests): a product outside int32 stops the process, naming the line. */
#include <stdio.h>
#include <stdlib.h>
static inline int32_t hil_fx_fit(int64_t v, int line)
{
	if (v != (int32_t)v) {
		fprintf(stderr, "hil_fx: product out of int32 range at line %d: %lld\n", line,
		        (long long)v);
		abort();
	}
	return (int32_t)v;
}
#define HIL_MUL16(a, b) hil_fx_fit(((int64_t)(a) * (b)) >> 16, __LINE__)
#define HIL_MUL24(a, b) hil_fx_fit(((int64_t)(a) * (b)) >> 24, __LINE__)
#define HIL_MUL32(a, b) hil_fx_fit(((int64_t)(a) * (b)) >> 32, __LINE__)
#else
#define HIL_MUL16(a, b) ((int32_t)(((int64_t)(a) * (b)) >> 16))
#define HIL_MUL24(a, b) ((int32_t)(((int64_t)(a) * (b)) >> 24))
#define HIL_MUL32(a, b) ((int32_t)(((int64_t)(a) * (b)) >> 32))
#endif
#endif

/* n / d for n >> 16 < d: the quotient fits 16 bits (the AVR's is avr/hil_mul.S). */
#ifndef HIL_UDIV31_16
#define HIL_UDIV31_16(n, d) ((uint16_t)((uint32_t)(n) / (uint16_t)(d)))
#endif

/* a b / 2^s for a constant s: the routine with the largest shift <= s, then the rest
 * (< 8 bits: the routine's result is at most 2^7 times the value, which the formats leave
 * room for); below 16, the 16-bit routine's result times 2^(16 - s). */
#define FMUL_S(a, b, s)                                            \
	((s) >= 32   ? HIL_MUL32((a), (b)) >> ((s) >= 32 ? (s)-32 : 0) \
	 : (s) >= 24 ? HIL_MUL24((a), (b)) >> ((s) >= 24 ? (s)-24 : 0) \
	 : (s) >= 16 ? HIL_MUL16((a), (b)) >> ((s) >= 16 ? (s)-16 : 0) \
	             : HIL_MUL16((a), (b)) * ((int32_t)1 << ((s) < 16 ? 16 - (s) : 0)))
/* a (format qa) times b (qb) in format qo. */
#define FMUL(a, qa, b, qb, qo) ((int32_t)FMUL_S((a), (b), (qa) + (qb) - (qo)))

/* v clamped to [lo, hi]. */
static inline int32_t hil_clamp32(int32_t v, int32_t lo, int32_t hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

static inline int32_t hil_min32(int32_t a, int32_t b)
{
	return a < b ? a : b;
}

static inline int32_t hil_abs32(int32_t v)
{
	return v < 0 ? -v : v;
}

#endif /* HIL_FX_H */
