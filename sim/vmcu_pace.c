/*
 * vmcu_pace.c: emulated time against wall time.
 *
 * A cycle timer every IO_PERIOD_US of emulated time serves the pty and, in realtime mode,
 * waits whenever emulated time has run ahead of wall time; the AVR's sleep callback does
 * the same while the firmware sleeps. In lockstep mode nothing is paced: a burst of input
 * starts a step, and emulated time stops once the step is over and the AVR sleeps with
 * nothing in flight, until the next byte arrives (hil_vmcu.c's header comment says more).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "avr_extint.h"
#include "sim_avr.h"
#include "sim_gdb.h"
#include "sim_time.h"

#include "vmcu.h"
#include "vmcu_log.h"
#include "vmcu_pace.h"
#include "vmcu_pty.h"
#include "vmcu_sig.h"

#define IO_PERIOD_US 100u        /* emulated time between two services of the pty */
#define LAG_LIMIT_NS 250000000LL /* realtime: further behind than this, re-anchor */
/* realtime: behind wall time by more than this is reported (a line when it is over), so
 * that a late reply can be laid at the emulator's door rather than the firmware's */
#define LAG_REPORT_NS 1000000LL
/* realtime: wait only when this far ahead of wall time (each wait oversleeps by ~60 us;
 * PWM timers make the AVR's sleeps as short as 128 us) */
#define PACE_SLACK_NS 500000LL

/* ------------------------------------------------------------------ time */

int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t cycles_to_ns(const struct vmcu_pace *p, avr_cycle_count_t c)
{
	return (int64_t)((unsigned __int128)c * 1000000000u / p->avr->frequency);
}

/* Realtime: how far emulated time at cycle c is ahead of wall time (negative: behind). */
static int64_t ahead_ns(const struct vmcu_pace *p, avr_cycle_count_t c)
{
	return cycles_to_ns(p, c - p->anchor_cycle) - (now_ns() - p->anchor_wall_ns);
}

void pace_reanchor(struct vmcu_pace *p)
{
	p->anchor_wall_ns = now_ns();
	p->anchor_cycle = p->avr->cycle;
}

/* ------------------------------------------------------------------ lockstep */

static avr_cycle_count_t release_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	struct vmcu_pace *p = param;
	(void)avr;
	(void)when;
	pty_pump(p->pty);
	return 0;
}

/* Lockstep: bytes just came from the host. If they start a new burst (nothing of the last
 * one is still queued or being received), they start a new step: at the end of the current
 * step, or now if that is over. Only emulated time decides, so runs are repeatable; the
 * price is that a host must write each frame with one write(): a frame written in pieces,
 * the next piece after the UART has taken in the last, would be split by a step. */
static void lockstep_burst(void *pace)
{
	struct vmcu_pace *p = pace;
	struct vmcu_pty *pty = p->pty;
	avr_cycle_count_t now = p->avr->cycle;
	avr_cycle_count_t byte =
		pty->uart && pty->uart->cycles_per_byte ? pty->uart->cycles_per_byte : 16000;
	if (pty_rx_count(pty) || !pty_uart_rx_idle(pty) || now - pty->last_rx_cycle < 2 * byte)
		return; /* the same burst, going on */
	avr_cycle_count_t start = p->step_start + p->step;
	if (start < now)
		start = now;
	p->step_start = start;
	pty->rx_release = start;
	if (start > now)
		avr_cycle_timer_register(p->avr, start - now, release_timer, p);
}

static int lockstep_idle(const struct vmcu_pace *p)
{
	const struct vmcu_pty *pty = p->pty;
	return pty_rx_count(pty) == 0 && pty_uart_rx_idle(pty) && pty_uart_tx_idle(pty) &&
	       p->avr->cycle >= p->step_start + p->step && !pty->reset_request && !sig_stop();
}

/* ------------------------------------------------------------------ realtime */

/* Realtime: an episode of emulated time behind wall time by more than LAG_REPORT_NS gets
 * one line once it is over, with its wall times on CLOCK_MONOTONIC (the clock of the
 * bench's perf_counter): "behind real time by up to 3.2 ms from 12.345678 to 12.351234 s". */
static void track_lag(struct vmcu_pace *p, int64_t ahead)
{
	if (-ahead > LAG_REPORT_NS) {
		int64_t now = now_ns();
		if (!p->lag_from_ns)
			p->lag_from_ns = now + ahead; /* when it was last on time, as far as we know */
		if (-ahead > p->lag_max_ns)
			p->lag_max_ns = -ahead;
		return;
	}
	if (p->lag_from_ns) {
		msg("behind real time by up to %.3f ms from %.6f to %.6f s", p->lag_max_ns / 1e6,
		    p->lag_from_ns / 1e9, now_ns() / 1e9);
		p->lag_from_ns = p->lag_max_ns = 0;
	}
}

static void pace_realtime(struct vmcu_pace *p, avr_cycle_count_t target, int wake_on_input)
{
	for (;;) {
		int64_t a = ahead_ns(p, target);
		track_lag(p, a);
		if (a < -LAG_LIMIT_NS) { /* cannot keep up: do not try to catch up in a burst */
			p->lag_events++;
			if (log_verbose())
				msg("fell behind real time by %.1f ms at %.3f s emulated", -a / 1e6,
				    (double)p->avr->cycle / p->avr->frequency);
			pace_reanchor(p);
			return;
		}
		if (a <= 0 || sig_stop())
			return;
		uint32_t before = pty_rx_count(p->pty);
		pty_wait(p->pty, a);
		pty_pump(p->pty);
		if (p->pty->reset_request || (wake_on_input && pty_rx_count(p->pty) != before))
			return;
	}
}

/* ------------------------------------------------------------------ INT0/INT1 */

/* simavr 1.6 polls a level-triggered INT0/INT1 pin at every cycle while it is low, even
 * with the interrupt disabled (EIMSK), so a PWM output on PD2/PD3 (OC2B) makes sleeping
 * firmware ~10x slower to simulate. Keep its strict (repeating) level trigger only for the
 * INTs that are enabled. */
static void extint_tune(struct vmcu_pace *p)
{
	for (uint8_t n = 0; n < 2; n++) {
		int enabled = 0;
		if (p->extint)
			enabled = avr_regbit_get(p->avr, p->extint->eint[n].vector.enable) != 0;
		if (enabled != p->extint_strict[n]) {
			avr_extint_set_strict_lvl_trig(p->avr, n, (uint8_t)enabled);
			p->extint_strict[n] = enabled;
		}
	}
}

static void find_extint(struct vmcu_pace *p)
{
	for (avr_io_t *i = p->avr->io_port; i; i = i->next)
		if (i->kind && strcmp(i->kind, "extint") == 0)
			p->extint = (avr_extint_t *)i;
	p->extint_strict[0] = p->extint_strict[1] = 1; /* simavr's default */
	extint_tune(p);
}

/* ------------------------------------------------------------------ timers */

static avr_cycle_count_t io_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	struct vmcu_pace *p = param;
	if (avr->gdb)
		avr_gdb_processor(avr, 0);
	pty_pump(p->pty);
	extint_tune(p);
	if (p->mode == MODE_REALTIME) {
		int64_t a = ahead_ns(p, avr->cycle);
		track_lag(p, a);
		if (a > PACE_SLACK_NS)
			pace_realtime(p, avr->cycle, 1);
	}
	return when + p->io_period;
}

static void io_reset(avr_io_t *port)
{
	struct vmcu_pace *p = (struct vmcu_pace *)port;
	/* every reset (ours, the watchdog's) empties the cycle-timer pool */
	avr_cycle_timer_register(p->avr, p->io_period, io_timer, p);
}

static void sleep_cb(avr_t *avr, avr_cycle_count_t how_long);

struct vmcu_pace *pace_setup(avr_t *avr, struct vmcu_pty *pty, const struct vmcu_opts *o)
{
	struct vmcu_pace *p = calloc(1, sizeof(*p));
	if (!p)
		die(EXIT_RUNTIME, "out of memory");
	p->avr = avr;
	p->pty = pty;
	p->mode = o->mode;
	p->io_period = avr_usec_to_cycles(avr, IO_PERIOD_US);
	p->step = (avr_cycle_count_t)(o->step_ms * 1e-3 * avr->frequency);
	p->io = (avr_io_t){.kind = "hil-vmcu", .reset = io_reset};
	avr_register_io(avr, &p->io);
	avr_cycle_timer_register(avr, p->io_period, io_timer, p);
	find_extint(p);
	if (p->mode == MODE_LOCKSTEP)
		pty->on_input = lockstep_burst;
	pty->ctx = p;
	return p;
}

void pace_start(struct vmcu_pace *p)
{
	p->avr->custom.data = p;
	p->avr->sleep = sleep_cb;
	pace_reanchor(p);
}

void pace_reset(struct vmcu_pace *p)
{
	p->pty->rx_release = 0;
	p->step_start = p->avr->cycle;
	if (p->mode == MODE_REALTIME)
		pace_reanchor(p);
}

static void sleep_cb(avr_t *avr, avr_cycle_count_t how_long)
{
	struct vmcu_pace *p = avr->custom.data;
	p->sleep_cycles += how_long + 1;
	/* This runs at every cycle timer while the AVR sleeps, which can be every few cycles:
	 * no system call here unless there is something to do; io_timer reads the pty. */
	if (pty_tx_count(p->pty))
		pty_pump(p->pty);
	if (p->mode == MODE_REALTIME) {
		if (ahead_ns(p, avr->cycle + how_long) > PACE_SLACK_NS)
			pace_realtime(p, avr->cycle + how_long, 1);
		return;
	}
	/* Lockstep: while the AVR sleeps with nothing in flight and the step is over, emulated
	 * time stands still until the next byte. */
	if (!lockstep_idle(p))
		return;
	pty_pump(p->pty); /* anything new? */
	if (!lockstep_idle(p))
		return;
	int64_t t0 = now_ns();
	while (lockstep_idle(p)) {
		pty_wait(p->pty, avr->gdb ? 20000000 : -1);
		if (avr->gdb)
			avr_gdb_processor(avr, 0);
		pty_pump(p->pty);
	}
	p->frozen_ns += now_ns() - t0;
}
