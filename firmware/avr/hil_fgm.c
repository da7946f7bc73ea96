/*
 * hil_fgm.c - the horizon MPC's QP in AVR assembly: its fast-gradient iterations (HIL_FGM)
 * and its gradient's rows (HIL_GRAD_ROWS) for core/hil_qp.c, declared in hil_fixed.h.
 *
 * The same integer arithmetic as the portable C of hil_qp.c, so the host and the AVR
 * compute the same bits. hil_fgm, row by row: acc = -q + rem + sum M y (hil_dot16's
 * multiply-accumulate), v = acc >> 15, w+ = v clipped to [lo, hi] (rem = acc's low 15 bits,
 * or one half where clipped), y_next = w+ + (2^14 + beta (w+ - w)) >> 15 but after the last
 * iteration, w = w+; then y and y_next swap. avr-gcc's code for that loop spent 170 cycles
 * a row beyond the products (its 32-bit values spilled to the frame); this about 60.
 * The argument (r25:r24) points at fgm_args_t: m 0, y 2, row 4, lo 6, hi 8, beta 10, n 12,
 * iterations 13, y_next 14 (iterations, y and y_next are left as scratch); a row
 * (fgm_row_t) is q 0 (int32), rem 4, w 6, 8 bytes; M's rows are 16 bytes apart. rem is in
 * [0, 2^15), so it adds to q zero-extended.
 *
 * Registers: r2:r3 y, r4:r5 lo, r6:r7 hi, r8:r9 y_next (walking), r10 n, r11 momentum,
 * r12 rows left, r13 zero, r14 products left, r15 the bytes from a row's end to the next
 * row, r16:r17 beta, r18-r21 scratch, r22-r25 acc, X M, Y the row (the stack between
 * iterations), Z y.
 */
#include <stdint.h>

__asm__(".section .text.hil_fgm,\"ax\",@progbits\n"
        ".global hil_fgm\n"
        ".type hil_fgm, @function\n"
        "hil_fgm:\n"
        "push r2\n push r3\n push r4\n push r5\n push r6\n push r7\n push r8\n push r9\n"
        "push r10\n push r11\n push r12\n push r13\n push r14\n push r15\n push r16\n"
        "push r17\n push r28\n push r29\n push r24\n push r25\n"
        "movw r30, r24\n"
        "ldd r4, Z+6\n ldd r5, Z+7\n"     /* lo */
        "ldd r6, Z+8\n ldd r7, Z+9\n"     /* hi */
        "ldd r16, Z+10\n ldd r17, Z+11\n" /* beta */
        "ldd r10, Z+12\n"                 /* n */
        "clr r13\n"
        "ldi r18, 16\n sub r18, r10\n sub r18, r10\n mov r15, r18\n"  /* 16 - 2 n */
        "0:\n"                                                        /* an iteration */
        "in r28, 0x3d\n in r29, 0x3e\n ldd r30, Y+2\n ldd r31, Y+1\n" /* Z = the argument */
        "ldd r18, Z+13\n tst r18\n brne 9f\n rjmp 8f\n"
        "9:\n dec r18\n std Z+13, r18\n mov r11, r18\n"             /* momentum but in the last */
        "ld r26, Z\n ldd r27, Z+1\n"                                /* X = m */
        "ldd r2, Z+2\n ldd r3, Z+3\n"                               /* y */
        "ldd r8, Z+14\n ldd r9, Z+15\n"                             /* y_next */
        "std Z+2, r8\n std Z+3, r9\n std Z+14, r2\n std Z+15, r3\n" /* swapped for the next */
        "ldd r18, Z+4\n ldd r29, Z+5\n mov r28, r18\n"              /* Y = row */
        "mov r12, r10\n"
        "1:\n" /* a row: acc = q + rem */
        "ld r22, Y\n ldd r23, Y+1\n ldd r24, Y+2\n ldd r25, Y+3\n"
        "ldd r18, Y+4\n ldd r19, Y+5\n"
        "add r22, r18\n adc r23, r19\n adc r24, r13\n adc r25, r13\n"
        "movw r30, r2\n"
        "mov r14, r10\n"
        "2:\n" /* acc += m[j] y[j] */
        "ld r18, X+\n ld r19, X+\n ld r20, Z+\n ld r21, Z+\n"
        "muls r19, r21\n add r24, r0\n adc r25, r1\n"
        "mul r18, r20\n add r22, r0\n adc r23, r1\n adc r24, r13\n adc r25, r13\n"
        "mulsu r19, r20\n sbc r25, r13\n add r23, r0\n adc r24, r1\n adc r25, r13\n"
        "mulsu r21, r18\n sbc r25, r13\n add r23, r0\n adc r24, r1\n adc r25, r13\n"
        "dec r14\n brne 2b\n"
        "add r26, r15\n adc r27, r13\n" /* X: the next row of M */
        /* v = acc >> 15 in r21:r20:r19 (24 bits) */
        "mov r18, r23\n mov r19, r24\n mov r20, r25\n"
        "clr r21\n sbrc r25, 7\n com r21\n"
        "lsl r18\n rol r19\n rol r20\n rol r21\n"
        "mov r18, r5\n lsl r18\n sbc r18, r18\n"              /* lo's sign byte */
        "cp r19, r4\n cpc r20, r5\n cpc r21, r18\n brlt 3f\n" /* v < lo */
        "mov r18, r7\n lsl r18\n sbc r18, r18\n"              /* hi's sign byte */
        "cp r6, r19\n cpc r7, r20\n cpc r18, r21\n brlt 4f\n" /* hi < v */
        "mov r18, r23\n andi r18, 0x7f\n"
        "std Y+4, r22\n std Y+5, r18\n" /* rem = acc & 0x7fff */
        "mov r24, r19\n mov r25, r20\n" /* w+ = v */
        "rjmp 5f\n"
        "3:\n movw r24, r4\n rjmp 6f\n"                      /* w+ = lo */
        "4:\n movw r24, r6\n"                                /* w+ = hi */
        "6:\n std Y+4, r13\n ldi r18, 0x40\n std Y+5, r18\n" /* rem = 2^14 */
        "5:\n tst r11\n breq 7f\n"
        "ldd r18, Y+6\n ldd r19, Y+7\n"
        "movw r20, r24\n sub r20, r18\n sbc r21, r19\n"       /* d = w+ - w */
        "ldi r22, 0x00\n ldi r23, 0x40\n clr r18\n clr r19\n" /* step = 2^14 */
        "muls r17, r21\n add r18, r0\n adc r19, r1\n"
        "mul r16, r20\n add r22, r0\n adc r23, r1\n adc r18, r13\n adc r19, r13\n"
        "mulsu r17, r20\n sbc r19, r13\n add r23, r0\n adc r18, r1\n adc r19, r13\n"
        "mulsu r21, r16\n sbc r19, r13\n add r23, r0\n adc r18, r1\n adc r19, r13\n"
        "lsl r23\n rol r18\n rol r19\n" /* step >> 15 */
        "add r18, r24\n adc r19, r25\n"
        "movw r30, r8\n st Z+, r18\n st Z+, r19\n movw r8, r30\n" /* y_next */
        "7:\n std Y+6, r24\n std Y+7, r25\n"                      /* w = w+ */
        "adiw r28, 8\n"
        "dec r12\n breq 10f\n rjmp 1b\n"
        "10:\n rjmp 0b\n"
        "8:\n clr r1\n"
        "pop r25\n pop r24\n"
        "pop r29\n pop r28\n pop r17\n pop r16\n pop r15\n pop r14\n pop r13\n pop r12\n"
        "pop r11\n pop r10\n pop r9\n pop r8\n pop r7\n pop r6\n pop r5\n pop r4\n"
        "pop r3\n pop r2\n"
        "ret\n"
        ".size hil_fgm, .-hil_fgm\n");

/*
 * hil_grad_rows: the gradient's rows (HIL_GRAD_ROWS in core/hil_qp.c), the same integer
 * arithmetic as its C loop: A = g_i . x_hi and B = g_i . x_lo in one pass over the four
 * inputs (each mantissa loaded once), v = (A >> 1) + (B >> 15) clamped to +-2^24, and row
 * i's q = -v 2^6. The argument points at grad_args_t: g 0, x 2 (x_hi[4], then x_lo[4]),
 * row 4, n 6.
 *
 * Registers: r2-r5 B, r6:r7 x, r12 rows left, r13 zero, r14 inputs left, r16:r17 x_lo[j],
 * r18:r19 g[j], r20:r21 x_hi[j], r22-r25 A, then v, X g, Y the row, Z x.
 */
__asm__(".section .text.hil_grad_rows,\"ax\",@progbits\n"
        ".global hil_grad_rows\n"
        ".type hil_grad_rows, @function\n"
        "hil_grad_rows:\n"
        "push r2\n push r3\n push r4\n push r5\n push r6\n push r7\n push r12\n push r13\n"
        "push r14\n push r16\n push r17\n push r28\n push r29\n"
        "movw r30, r24\n"
        "ld r26, Z\n ldd r27, Z+1\n"    /* X = g */
        "ldd r6, Z+2\n ldd r7, Z+3\n"   /* x */
        "ldd r28, Z+4\n ldd r29, Z+5\n" /* Y = row */
        "ldd r12, Z+6\n"                /* n */
        "clr r13\n"
        "1:\n"
        "clr r22\n clr r23\n movw r24, r22\n movw r2, r22\n movw r4, r22\n"
        "movw r30, r6\n"
        "ldi r18, 4\n mov r14, r18\n"
        "2:\n"
        "ld r18, X+\n ld r19, X+\n ld r20, Z+\n ld r21, Z+\n ldd r16, Z+6\n ldd r17, Z+7\n"
        "muls r19, r21\n add r24, r0\n adc r25, r1\n" /* A += g x_hi */
        "mul r18, r20\n add r22, r0\n adc r23, r1\n adc r24, r13\n adc r25, r13\n"
        "mulsu r19, r20\n sbc r25, r13\n add r23, r0\n adc r24, r1\n adc r25, r13\n"
        "mulsu r21, r18\n sbc r25, r13\n add r23, r0\n adc r24, r1\n adc r25, r13\n"
        "muls r19, r17\n add r4, r0\n adc r5, r1\n" /* B += g x_lo */
        "mul r18, r16\n add r2, r0\n adc r3, r1\n adc r4, r13\n adc r5, r13\n"
        "mulsu r19, r16\n sbc r5, r13\n add r3, r0\n adc r4, r1\n adc r5, r13\n"
        "mulsu r17, r18\n sbc r5, r13\n add r3, r0\n adc r4, r1\n adc r5, r13\n"
        "dec r14\n brne 2b\n"
        "asr r25\n ror r24\n ror r23\n ror r22\n"   /* A >> 1 */
        "mov r18, r3\n mov r19, r4\n mov r20, r5\n" /* B >> 15 in r21:r20:r19, r18 its sign */
        "clr r21\n sbrc r5, 7\n com r21\n"
        "lsl r18\n rol r19\n rol r20\n rol r21\n"
        "mov r18, r21\n lsl r18\n sbc r18, r18\n"
        "add r22, r19\n adc r23, r20\n adc r24, r21\n adc r25, r18\n" /* v */
        "cpi r25, 0x01\n brge 3f\n"                                   /* v >= 2^24 */
        "cpi r25, 0xff\n brlt 4f\n"                                   /* v < -2^24 */
        "rjmp 5f\n"
        "3:\n ldi r25, 0x01\n rjmp 6f\n"
        "4:\n ldi r25, 0xff\n"
        "6:\n clr r22\n clr r23\n clr r24\n"
        "5:\n com r25\n com r24\n com r23\n neg r22\n" /* -v */
        "sbci r23, 0xff\n sbci r24, 0xff\n sbci r25, 0xff\n"
        "ldi r18, 6\n"
        "7:\n lsl r22\n rol r23\n rol r24\n rol r25\n dec r18\n brne 7b\n" /* << 6 */
        "st Y, r22\n std Y+1, r23\n std Y+2, r24\n std Y+3, r25\n"
        "adiw r28, 8\n"
        "dec r12\n breq 8f\n rjmp 1b\n"
        "8:\n clr r1\n"
        "pop r29\n pop r28\n pop r17\n pop r16\n pop r14\n pop r13\n pop r12\n pop r7\n"
        "pop r6\n pop r5\n pop r4\n pop r3\n pop r2\n"
        "ret\n"
        ".size hil_grad_rows, .-hil_grad_rows\n");
