/*
 * vmcu_pace.h: the pacer, emulated time against wall time (vmcu_pace.c), a part with its
 * own struct. It drives the pty bridge (struct vmcu_pty) and hears from it through one
 * callback, pty->on_event.
 */
#ifndef VMCU_PACE_H
#define VMCU_PACE_H

#include <stdint.h>

#include "avr_extint.h"
#include "sim_avr.h"

#include "vmcu.h"
#include "vmcu_pty.h"

struct vmcu_pace {
	avr_io_t io; /* first: its reset hook re-arms the pacer's timer */
	avr_t *avr;
	struct vmcu_pty *pty;
	enum vmcu_mode mode;
	avr_cycle_count_t io_period, step;
	avr_cycle_count_t check_period, next_check; /* realtime: pace_check() */
	avr_extint_t *extint;
	int extint_strict[2];
	/* realtime: the wall time at which emulated time was anchor_cycle */
	int64_t anchor_wall_ns;
	avr_cycle_count_t anchor_cycle;
	int64_t lag_from_ns, lag_max_ns; /* realtime: the lag episode under way */
	avr_cycle_count_t step_start;    /* lockstep: emulated start of the current step */

	/* for the report */
	uint64_t sleep_cycles, lag_events;
	int64_t frozen_ns;
};

/* CLOCK_MONOTONIC in ns */
int64_t now_ns(void);

/* the pacer of avr and pty for o's mode: its timer (armed again at every reset), the
 * lockstep step, the external interrupts' tuning; after pty_connect() */
struct vmcu_pace *pace_setup(avr_t *avr, struct vmcu_pty *pty, const struct vmcu_opts *o);
/* the AVR's sleep callback, and emulated time anchored to wall time now; after
 * start_gdb(), whose avr_gdb_init() installs its own sleep callback */
void pace_start(struct vmcu_pace *p);
/* after an external reset: a new step, a new anchor */
void pace_reset(struct vmcu_pace *p);
/* realtime, the AVR awake: the run loop calls this when the cycle reaches p->next_check
 * (never in lockstep): the pty read, emulated time held to wall time */
void pace_check(struct vmcu_pace *p);
/* realtime: emulated time now is wall time now */
void pace_reanchor(struct vmcu_pace *p);

#endif /* VMCU_PACE_H */
