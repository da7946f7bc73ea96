/*
 * vmcu_prof.h: the cycle profile of the firmware's marked stages (vmcu_prof.c).
 */
#ifndef VMCU_PROF_H
#define VMCU_PROF_H

#include "sim_avr.h"

struct vmcu_prof;

/* --profile PATH: open PATH (exit 2 if it cannot be written) and time the writes to GPIOR0
 * of avr; NULL (and GPIOR0 a plain register) without a PATH. After load_firmware(). */
struct vmcu_prof *prof_open(avr_t *avr, const char *path);
/* the per-stage summary at the end of the file, then close it; nothing for NULL */
void prof_close(struct vmcu_prof *p);

#endif /* VMCU_PROF_H */
