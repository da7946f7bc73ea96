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
#include <string.h>
#include <time.h>

#include "avr_extint.h"
#include "sim_avr.h"
#include "sim_gdb.h"
#include "sim_time.h"

#include "vmcu.h"
#include "vmcu_pace.h"
#include "vmcu_pty.h"

#define IO_PERIOD_US 100u        /* emulated time between two services of the pty */
#define LAG_LIMIT_NS 250000000LL /* realtime: further behind than this, re-anchor */
/* realtime: behind wall time by more than this is reported (a line when it is over), so
 * that a late reply can be laid at the emulator's door rather than the firmware's */
#define LAG_REPORT_NS 1000000LL
/* realtime: wait only when this far ahead of wall time (each wait oversleeps by ~60 us;
 * PWM timers make the AVR's sleeps as short as 128 us) */
#define PACE_SLACK_NS 500000LL

static avr_io_t io; /* our own module: its reset hook re-arms the pty timer */
static avr_cycle_count_t io_period, step;
static avr_extint_t *extint;
static int extint_strict[2];
/* realtime: the wall time at which emulated time was anchor_cycle */
static int64_t anchor_wall_ns;
static avr_cycle_count_t anchor_cycle;

/* ------------------------------------------------------------------ time */

int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t cycles_to_ns(avr_cycle_count_t c)
{
	return (int64_t)((unsigned __int128)c * 1000000000u / g.avr->frequency);
}

/* Realtime: how far emulated time at cycle c is ahead of wall time (negative: behind). */
static int64_t ahead_ns(avr_cycle_count_t c)
{
	return cycles_to_ns(c - anchor_cycle) - (now_ns() - anchor_wall_ns);
}

void reanchor(void)
{
	anchor_wall_ns = now_ns();
	anchor_cycle = g.avr->cycle;
}

/* ------------------------------------------------------------------ lockstep */

static avr_cycle_count_t release_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	(void)avr;
	(void)when;
	(void)param;
	pump_io();
	return 0;
}

/* Lockstep: bytes just came from the host. If they start a new burst (nothing of the last
 * one is still queued or being received), they start a new step: at the end of the current
 * step, or now if that is over. Only emulated time decides, so runs are repeatable; the
 * price is that a host must write each frame with one write(): a frame written in pieces,
 * the next piece after the UART has taken in the last, would be split by a step. */
void lockstep_burst(void)
{
	avr_cycle_count_t now = g.avr->cycle;
	avr_cycle_count_t byte = g.uart && g.uart->cycles_per_byte ? g.uart->cycles_per_byte : 16000;
	if (pty_rx_count() || !uart_rx_idle() || now - g.last_rx_cycle < 2 * byte)
		return; /* the same burst, going on */
	avr_cycle_count_t start = g.step_start + step;
	if (start < now)
		start = now;
	g.step_start = start;
	g.rx_release = start;
	if (start > now)
		avr_cycle_timer_register(g.avr, start - now, release_timer, NULL);
}

static int lockstep_idle(void)
{
	return pty_rx_count() == 0 && uart_rx_idle() && uart_tx_idle() &&
	       g.avr->cycle >= g.step_start + step && !g.reset_pending && !g.stop_signal;
}

/* ------------------------------------------------------------------ realtime */

/* Realtime: an episode of emulated time behind wall time by more than LAG_REPORT_NS gets
 * one line once it is over, with its wall times on CLOCK_MONOTONIC (the clock of the
 * bench's perf_counter): "behind real time by up to 3.2 ms from 12.345678 to 12.351234 s". */
static int64_t lag_from_ns, lag_max_ns;

static void track_lag(int64_t ahead)
{
	if (-ahead > LAG_REPORT_NS) {
		int64_t now = now_ns();
		if (!lag_from_ns)
			lag_from_ns = now + ahead; /* when it was last on time, as far as we know */
		if (-ahead > lag_max_ns)
			lag_max_ns = -ahead;
		return;
	}
	if (lag_from_ns) {
		msg("behind real time by up to %.3f ms from %.6f to %.6f s", lag_max_ns / 1e6,
		    lag_from_ns / 1e9, now_ns() / 1e9);
		lag_from_ns = lag_max_ns = 0;
	}
}

static void pace_realtime(avr_cycle_count_t target, int wake_on_input)
{
	for (;;) {
		int64_t a = ahead_ns(target);
		track_lag(a);
		if (a < -LAG_LIMIT_NS) { /* cannot keep up: do not try to catch up in a burst */
			g.lag_events++;
			if (g.verbose)
				msg("fell behind real time by %.1f ms at %.3f s emulated", -a / 1e6,
				    (double)g.avr->cycle / g.avr->frequency);
			reanchor();
			return;
		}
		if (a <= 0 || g.stop_signal)
			return;
		uint32_t before = pty_rx_count();
		wait_io(a);
		pump_io();
		if (g.reset_pending || (wake_on_input && pty_rx_count() != before))
			return;
	}
}

/* ------------------------------------------------------------------ INT0/INT1 */

/* simavr 1.6 polls a level-triggered INT0/INT1 pin at every cycle while it is low, even
 * with the interrupt disabled (EIMSK), so a PWM output on PD2/PD3 (OC2B) makes sleeping
 * firmware ~10x slower to simulate. Keep its strict (repeating) level trigger only for the
 * INTs that are enabled. */
static void extint_tune(void)
{
	for (uint8_t n = 0; n < 2; n++) {
		int enabled = 0;
		if (extint)
			enabled = avr_regbit_get(g.avr, extint->eint[n].vector.enable) != 0;
		if (enabled != extint_strict[n]) {
			avr_extint_set_strict_lvl_trig(g.avr, n, (uint8_t)enabled);
			extint_strict[n] = enabled;
		}
	}
}

void find_extint(void)
{
	for (avr_io_t *i = g.avr->io_port; i; i = i->next)
		if (i->kind && strcmp(i->kind, "extint") == 0)
			extint = (avr_extint_t *)i;
	extint_strict[0] = extint_strict[1] = 1; /* simavr's default */
	extint_tune();
}

/* ------------------------------------------------------------------ timers */

static avr_cycle_count_t io_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	(void)param;
	if (avr->gdb)
		avr_gdb_processor(avr, 0);
	pump_io();
	extint_tune();
	if (g.mode == MODE_REALTIME) {
		int64_t a = ahead_ns(avr->cycle);
		track_lag(a);
		if (a > PACE_SLACK_NS)
			pace_realtime(avr->cycle, 1);
	}
	return when + io_period;
}

static void io_reset(avr_io_t *port)
{
	(void)port;
	/* every reset (ours, the watchdog's) empties the cycle-timer pool */
	avr_cycle_timer_register(g.avr, io_period, io_timer, NULL);
}

void setup_pacing(void)
{
	io_period = avr_usec_to_cycles(g.avr, IO_PERIOD_US);
	step = (avr_cycle_count_t)(g.step_ms * 1e-3 * g.freq);
	io = (avr_io_t){.kind = "hil-vmcu", .reset = io_reset};
	avr_register_io(g.avr, &io);
	avr_cycle_timer_register(g.avr, io_period, io_timer, NULL);
}

void sleep_cb(avr_t *avr, avr_cycle_count_t how_long)
{
	g.sleep_cycles += how_long + 1;
	/* This runs at every cycle timer while the AVR sleeps, which can be every few cycles:
	 * no system call here unless there is something to do; io_timer reads the pty. */
	if (pty_tx_count())
		pump_io();
	if (g.mode == MODE_REALTIME) {
		if (ahead_ns(avr->cycle + how_long) > PACE_SLACK_NS)
			pace_realtime(avr->cycle + how_long, 1);
		return;
	}
	/* Lockstep: while the AVR sleeps with nothing in flight and the step is over, emulated
	 * time stands still until the next byte. */
	if (!lockstep_idle())
		return;
	pump_io(); /* anything new? */
	if (!lockstep_idle())
		return;
	int64_t t0 = now_ns();
	while (lockstep_idle()) {
		wait_io(avr->gdb ? 20000000 : -1);
		if (avr->gdb)
			avr_gdb_processor(avr, 0);
		pump_io();
	}
	g.frozen_ns += now_ns() - t0;
}
