/*
 * hil_mark.h - the controller core's stage marks on the AVR (HIL_MARK in hil_core.c), put in
 * front of every firmware source by the Makefile (-include).
 *
 * A mark writes the stage number to GPIOR0, an I/O register nothing else uses: ldi + out,
 * 2 cycles and 4 bytes of flash. The virtual MCU's --profile reads its cycle counter at each
 * such write (docs/vmcu.md); on a board the writes do nothing. There is no "memory" clobber:
 * it would keep loads and stores from moving across a mark, but cost 72 cycles a step
 * instead of 24 and 102 bytes instead of 42, and changed no stage by more than 26 cycles.
 */
#ifndef HIL_MARK_H
#define HIL_MARK_H

#include <avr/io.h>

#define HIL_MARK(stage) \
	__asm__ __volatile__("out %0, %1" ::"I"(_SFR_IO_ADDR(GPIOR0)), "r"((uint8_t)(stage)))

#endif /* HIL_MARK_H */
