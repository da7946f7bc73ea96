/*
 * vmcu_load.h: the AVR and its flash (vmcu_load.c).
 */
#ifndef VMCU_LOAD_H
#define VMCU_LOAD_H

/* g.avr made for g.mcu at g.freq (both checked against the ELF, or taken from it), the
 * ELF and the bootloader in its flash; exit 2 if they do not fit or cannot be read */
void load_firmware(void);
/* the flash as Intel HEX (the erased 16-byte lines left out); a warning if it cannot */
void write_flash_hex(const char *path);

#endif /* VMCU_LOAD_H */
