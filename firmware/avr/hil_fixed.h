/*
 * hil_fixed.h - the AVR's fixed-point multiply-accumulate for the controller core
 * (HIL_MAC16 in hil_qp.c), put in front of every firmware source by the Makefile (-include).
 *
 * acc += a * b, int16 x int16 -> int32, from the hardware multiplier's four 8x8 products
 * (muls for the high bytes, mul for the low ones, mulsu for the cross terms, the carry of
 * each signed cross product extending its sign). avr-gcc calls __mulhisi3 for the same C
 * expression: ~140 cycles a product in the QP's loop, ~40 with this. The result is exact,
 * so the host's plain C gives the same bits.
 */
#ifndef HIL_FIXED_H
#define HIL_FIXED_H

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

#endif /* HIL_FIXED_H */
