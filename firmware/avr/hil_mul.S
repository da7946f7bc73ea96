/*
 * hil_mul.S - the controller core's 32 x 32-bit fixed-point products on the AVR
 * (HIL_MUL16/24/32 in core/hil_fx.h, declared in avr/hil_fixed.h).
 *
 * int32_t hil_mulN_avr(int32_t a, int32_t b) = floor(a b / 2^N), N = 16, 24, 32: bytes N/8
 * to N/8 + 3 of the signed 64-bit product, exact, as the host's int64 arithmetic gives
 * them. avr-gcc's own code for the C expression calls __mulsidi3 and a 64-bit shift loop
 * (~400 cycles); this is ~110. The unsigned product is summed column by column (byte
 * position k = i + j of a_i b_j): a product adds its low byte at k, its high byte at k + 1
 * and the carry at k + 2, which cannot overflow there (it holds at most the carries of
 * column k), so every carry is kept. The sign: a b = ua ub - 2^32 (a < 0 ? ub : 0)
 * - 2^32 (b < 0 ? ua : 0) mod 2^64.
 *
 * avr-gcc's convention: a in r25:r22, b in r21:r18, the result in r25:r22; r18-r27, r30,
 * r31 and r0 are the callee's, r1 must be zero on return, r2-r17 and r28-r29 are saved.
 * Accumulator: P1 r26, P2 r27, P3 r30, P4 r31, P5 r16, P6 r17, P7 r28; r29 holds zero.
 */
#define A0 r22
#define A1 r23
#define A2 r24
#define A3 r25
#define B0 r18
#define B1 r19
#define B2 r20
#define B3 r21
#define P1 r26
#define P2 r27
#define P3 r30
#define P4 r31
#define P5 r16
#define P6 r17
#define P7 r28
#define ZERO r29

.macro MACC ra, rb, lo, hi, carry
	mul \ra, \rb
	add \lo, r0
	adc \hi, r1
	adc \carry, ZERO
.endm

/* Columns 0-3 (P1..P5), the ones every routine needs, P2..P5 cleared first. */
.macro LOW_COLUMNS
	clr ZERO
	clr P2
	clr P3
	clr P4
	clr P5
	mul A0, B0
	mov P1, r1
	MACC A0, B1, P1, P2, P3
	MACC A1, B0, P1, P2, P3
	MACC A0, B2, P2, P3, P4
	MACC A1, B1, P2, P3, P4
	MACC A2, B0, P2, P3, P4
	MACC A0, B3, P3, P4, P5
	MACC A1, B2, P3, P4, P5
	MACC A2, B1, P3, P4, P5
	MACC A3, B0, P3, P4, P5
.endm

/* Column 4 (P4, P5) with its carry into P6: the 24- and 32-bit routines. */
.macro COLUMN4
	MACC A1, B3, P4, P5, P6
	MACC A2, B2, P4, P5, P6
	MACC A3, B1, P4, P5, P6
.endm

/* a product's low byte at k and high byte at k + 1, no carry beyond (a routine's top) */
.macro MADD ra, rb, lo, hi
	mul \ra, \rb
	add \lo, r0
	adc \hi, r1
.endm

/* The sign: subtract b (a < 0) and a (b < 0) from the bytes from P4 up, as far as the
 * routine keeps them (n = 2, 3 or 4 bytes). */
.macro SIGN n
	sbrs A3, 7
	rjmp 1f
	sub P4, B0
	sbc P5, B1
	.if \n > 2
	sbc P6, B2
	.endif
	.if \n > 3
	sbc P7, B3
	.endif
1:	sbrs B3, 7
	rjmp 2f
	sub P4, A0
	sbc P5, A1
	.if \n > 2
	sbc P6, A2
	.endif
	.if \n > 3
	sbc P7, A3
	.endif
2:
.endm

/* bits 16..47: P2..P5; columns 4 and 5 only as far as P5. P5 and ZERO are saved. */
	.section .text.hil_mul16_avr, "ax", @progbits
	.global hil_mul16_avr
	.type hil_mul16_avr, @function
hil_mul16_avr:
	push P5
	push ZERO
	LOW_COLUMNS
	MADD A1, B3, P4, P5
	MADD A2, B2, P4, P5
	MADD A3, B1, P4, P5
	mul A2, B3
	add P5, r0
	mul A3, B2
	add P5, r0
	SIGN 2
	mov A0, P2
	mov A1, P3
	mov A2, P4
	mov A3, P5
	clr r1
	pop ZERO
	pop P5
	ret
	.size hil_mul16_avr, . - hil_mul16_avr

/* bits 24..55: P3..P6. */
	.section .text.hil_mul24_avr, "ax", @progbits
	.global hil_mul24_avr
	.type hil_mul24_avr, @function
hil_mul24_avr:
	push P5
	push P6
	push ZERO
	clr P6
	LOW_COLUMNS
	COLUMN4
	MADD A2, B3, P5, P6
	MADD A3, B2, P5, P6
	mul A3, B3
	add P6, r0
	SIGN 3
	movw A0, P3 /* P3, P4 */
	movw A2, P5 /* P5, P6 */
	clr r1
	pop ZERO
	pop P6
	pop P5
	ret
	.size hil_mul24_avr, . - hil_mul24_avr

/* bits 32..63: P4..P7. */
	.section .text.hil_mul32_avr, "ax", @progbits
	.global hil_mul32_avr
	.type hil_mul32_avr, @function
hil_mul32_avr:
	push P5
	push P6
	push P7
	push ZERO
	clr P6
	clr P7
	LOW_COLUMNS
	COLUMN4
	MACC A2, B3, P5, P6, P7
	MACC A3, B2, P5, P6, P7
	MADD A3, B3, P6, P7
	SIGN 4
	mov A0, P4
	mov A1, P5
	mov A2, P6
	mov A3, P7
	clr r1
	pop ZERO
	pop P7
	pop P6
	pop P5
	ret
	.size hil_mul32_avr, . - hil_mul32_avr

/*
 * uint16_t hil_udiv31_16_avr(uint32_t n, uint16_t d) = n / d for n >> 16 < d (the quotient
 * fits 16 bits; core/hil_core.c's div_q normalises to n < 2^31, d in [2^15, 2^16)): a
 * restoring division of 16 steps, ~180 cycles against ~600 for avr-gcc's 32-bit one. The
 * remainder R is n's high half, n's low half L shifts into it a bit a step and takes the
 * quotient's bits from the right; a bit shifted out of R (R >= 2^16 > d) always subtracts.
 * n in r25:r22, d in r21:r20, the quotient in r25:r24.
 */
	.section .text.hil_udiv31_16_avr, "ax", @progbits
	.global hil_udiv31_16_avr
	.type hil_udiv31_16_avr, @function
hil_udiv31_16_avr:
	ldi r18, 16
1:	lsl r22
	rol r23
	rol r24
	rol r25
	brcs 2f
	cp r24, r20
	cpc r25, r21
	brlo 3f
2:	sub r24, r20
	sbc r25, r21
	inc r22
3:	dec r18
	brne 1b
	movw r24, r22
	ret
	.size hil_udiv31_16_avr, . - hil_udiv31_16_avr

/* The top bit of x (r25:r22) into the bottom of the square root's remainder (r20:r18). */
.macro TOP_BIT_IN
	lsl r22
	rol r23
	rol r24
	rol r25
	rol r18
	rol r19
	rol r20
.endm

/*
 * uint16_t hil_isqrt32_avr(uint32_t x) = floor(sqrt(x)): the digit-by-digit square root,
 * two bits of x a step into the remainder (24 bits: < 2^19), ~470 cycles against ~900 for
 * the C loop. x in r25:r22, the root in r25:r24.
 */
	.section .text.hil_isqrt32_avr, "ax", @progbits
	.global hil_isqrt32_avr
	.type hil_isqrt32_avr, @function
hil_isqrt32_avr:
	clr r18 /* remainder r20:r19:r18 */
	clr r19
	clr r20
	clr r26 /* root r27:r26 */
	clr r27
	ldi r21, 16
1:	TOP_BIT_IN
	TOP_BIT_IN
	movw r30, r26 /* trial = 4 root + 1 in r0:r31:r30 */
	clr r0
	lsl r30
	rol r31
	rol r0
	lsl r30
	rol r31
	rol r0
	ori r30, 1
	lsl r26
	rol r27
	cp r18, r30
	cpc r19, r31
	cpc r20, r0
	brlo 2f
	sub r18, r30
	sbc r19, r31
	sbc r20, r0
	ori r26, 1
2:	dec r21
	brne 1b
	movw r24, r26
	ret
	.size hil_isqrt32_avr, . - hil_isqrt32_avr
