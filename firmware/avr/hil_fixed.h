/*
 * hil_fixed.h - the AVR's fixed-point multiply-accumulate for the controller core
 * (HIL_MAC16 in hil_qp.c) and its 32-bit products (HIL_MUL*, hil_fx.h), put in front of
 * every firmware source by the Makefile (-include; the assembler sees none of it).
 *
 * acc += a * b, int16 x int16 -> int32, from the hardware multiplier's four 8x8 products
 * (muls for the high bytes, mul for the low ones, mulsu for the cross terms, the carry of
 * each signed cross product extending its sign). avr-gcc calls __mulhisi3 for the same C
 * expression: ~140 cycles a product in the QP's loop, ~40 with this. The result is exact,
 * so the host's plain C gives the same bits.
 */
#ifndef HIL_FIXED_H
#define HIL_FIXED_H
#ifndef __ASSEMBLER__

#include <stdint.h>

#define HIL_MAC16(acc, a, b)                                   \
	do {                                                       \
		uint8_t zero_;                                         \
		__asm__("clr %[z]\n\t"                                 \
		        "muls %B[x], %B[y]\n\t"                        \
		        "add %C[s], r0\n\t"                            \
		        "adc %D[s], r1\n\t"                            \
		        "mul %A[x], %A[y]\n\t"                         \
		        "add %A[s], r0\n\t"                            \
		        "adc %B[s], r1\n\t"                            \
		        "adc %C[s], %[z]\n\t"                          \
		        "adc %D[s], %[z]\n\t"                          \
		        "mulsu %B[x], %A[y]\n\t"                       \
		        "sbc %D[s], %[z]\n\t"                          \
		        "add %B[s], r0\n\t"                            \
		        "adc %C[s], r1\n\t"                            \
		        "adc %D[s], %[z]\n\t"                          \
		        "mulsu %B[y], %A[x]\n\t"                       \
		        "sbc %D[s], %[z]\n\t"                          \
		        "add %B[s], r0\n\t"                            \
		        "adc %C[s], r1\n\t"                            \
		        "adc %D[s], %[z]\n\t"                          \
		        "clr r1"                                       \
		        : [s] "+r"(acc), [z] "=&r"(zero_)              \
		        : [x] "a"((int16_t)(a)), [y] "a"((int16_t)(b)) \
		        : "r0");                                       \
	} while (0)

/* acc + sum a[j] b[j] over j < n (n >= 1), int16 x int16 -> int32: the QP's row product
 * as one loop of the multiply-accumulate above, its pointers in X and Z, ~32 cycles a
 * product (the C loop around HIL_MAC16 took ~39 and a call). r1 (avr-gcc's zero register)
 * is used by mul inside the loop and cleared after it: an interrupt handler clears its
 * own. */
static inline int32_t hil_dot16(int32_t acc, const int16_t *a, const int16_t *b, uint8_t n)
{
	uint8_t zero_;
	__asm__ __volatile__("clr %[z]\n\t"
	                     "1:\n\t"
	                     "ld r18, X+\n\t"
	                     "ld r19, X+\n\t"
	                     "ld r20, Z+\n\t"
	                     "ld r21, Z+\n\t"
	                     "muls r19, r21\n\t"
	                     "add %C[s], r0\n\t"
	                     "adc %D[s], r1\n\t"
	                     "mul r18, r20\n\t"
	                     "add %A[s], r0\n\t"
	                     "adc %B[s], r1\n\t"
	                     "adc %C[s], %[z]\n\t"
	                     "adc %D[s], %[z]\n\t"
	                     "mulsu r19, r20\n\t"
	                     "sbc %D[s], %[z]\n\t"
	                     "add %B[s], r0\n\t"
	                     "adc %C[s], r1\n\t"
	                     "adc %D[s], %[z]\n\t"
	                     "mulsu r21, r18\n\t"
	                     "sbc %D[s], %[z]\n\t"
	                     "add %B[s], r0\n\t"
	                     "adc %C[s], r1\n\t"
	                     "adc %D[s], %[z]\n\t"
	                     "dec %[n]\n\t"
	                     "brne 1b\n\t"
	                     "clr r1"
	                     : [s] "+r"(acc), [n] "+r"(n), [z] "=&r"(zero_), "+x"(a), "+z"(b)
	                     :
	                     : "r0", "r18", "r19", "r20", "r21", "memory");
	return acc;
}
#define HIL_DOT16(acc, a, b, n) hil_dot16((acc), (a), (b), (n))

/* The core's 32 x 32-bit fixed-point products (core/hil_fx.h): avr/hil_mul.S. */
int32_t hil_mul16_avr(int32_t a, int32_t b);
int32_t hil_mul24_avr(int32_t a, int32_t b);
int32_t hil_mul32_avr(int32_t a, int32_t b);
#define HIL_MUL16 hil_mul16_avr
#define HIL_MUL24 hil_mul24_avr
#define HIL_MUL32 hil_mul32_avr
uint16_t hil_udiv31_16_avr(uint32_t n, uint16_t d);
#define HIL_UDIV31_16 hil_udiv31_16_avr
uint16_t hil_isqrt32_avr(uint32_t x);
#define HIL_ISQRT32 hil_isqrt32_avr

/* The QP's fast-gradient iterations (hil_qp.c's fgm_args_t), in assembly: avr/hil_fgm.c. */
void hil_fgm(void *args);
#define HIL_FGM(args) hil_fgm(args)
/* The gradient's rows (hil_qp.c's grad_args_t), likewise. */
void hil_grad_rows(const void *args);
#define HIL_GRAD_ROWS(args) hil_grad_rows(args)

#endif /* __ASSEMBLER__ */
#endif /* HIL_FIXED_H */
