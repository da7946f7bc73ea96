/*
 * vmcu_load.h: the AVR and its flash (vmcu_load.c).
 */
#ifndef VMCU_LOAD_H
#define VMCU_LOAD_H

#include <stdint.h>

#include "sim_avr.h"

#include "vmcu.h"

/* the AVR that load_firmware() made, and what it runs */
struct vmcu_board {
	avr_t *avr;
	const char *mcu;    /* --mcu, or the ELF's */
	uint32_t freq;      /* --freq, or the ELF's [Hz] */
	uint32_t boot_base; /* the bootloader's start (byte address), 0 without one */
};

/* b's AVR made for --mcu at --freq (both checked against the ELF, or taken from it), the ELF
 * and the bootloader in its flash; exit 2 if they do not fit or cannot be read */
void load_firmware(const struct vmcu_opts *o, struct vmcu_board *b);
/* the flash as Intel HEX (the erased 16-byte lines left out); a warning if it cannot */
void write_flash_hex(const avr_t *avr, const char *path);

#endif /* VMCU_LOAD_H */
