/*
 * vmcu_pace.h: emulated time against wall time (vmcu_pace.c).
 */
#ifndef VMCU_PACE_H
#define VMCU_PACE_H

#include <stdint.h>

#include "sim_avr.h"

/* CLOCK_MONOTONIC in ns */
int64_t now_ns(void);
/* realtime: emulated time now is wall time now */
void reanchor(void);

/* the pty timer (armed again at every reset) and the lockstep step; after find_uart() */
void setup_pacing(void);
/* the AVR's sleep callback: pacing while it sleeps; install after avr_gdb_init() */
void sleep_cb(avr_t *avr, avr_cycle_count_t how_long);
/* lockstep: bytes just came from the host, maybe starting a new step */
void lockstep_burst(void);
/* INT0/INT1: find the MCU's external interrupts and tune their level trigger */
void find_extint(void);

#endif /* VMCU_PACE_H */
