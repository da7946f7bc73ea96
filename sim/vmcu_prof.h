/*
 * vmcu_prof.h: the cycle profile of the firmware's marked stages (vmcu_prof.c).
 */
#ifndef VMCU_PROF_H
#define VMCU_PROF_H

/* --profile FILE: open FILE (exit 2 if it cannot be written) and time the writes to GPIOR0;
 * without --profile nothing. After load_firmware(). */
void setup_profile(void);
/* the per-stage summary at the end of FILE, then close it */
void close_profile(void);

#endif /* VMCU_PROF_H */
