/*
 * vmcu_pace.c: emulated time against wall time.
 *
 * Realtime: emulated cycles are anchored to CLOCK_MONOTONIC, and the pty is served when
 * something happens rather than on a period. While the AVR sleeps, the sleep callback waits
 * in ppoll() on the pty until the wall time of the AVR's next event (the cycle timer that
 * ends the sleep), then spins the last SPIN_NS to be on time; input that comes meanwhile
 * ends the sleep at the emulated cycle of its arrival, so the firmware sees it as it would
 * on a board. While the AVR is awake, the run loop calls pace_check() every CHECK_US of
 * emulated time: a read of the pty and a wait if emulated time has run ahead. Output goes
 * to the pty as the AVR writes it (vmcu_pty.c). Falling behind by more than LAG_LIMIT_NS
 * re-anchors (no catch-up burst); each episode behind by more than LAG_REPORT_NS is
 * reported, as a "lag" status line.
 *
 * Lockstep: nothing is paced. A cycle timer every IO_PERIOD_US serves the pty, a burst of
 * input starts a step, and emulated time stops once the step is over and the AVR sleeps
 * with nothing in flight, until the next byte arrives (hil_vmcu.c's header comment says
 * more).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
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

#define IO_PERIOD_US 100u /* lockstep: emulated time between two services of the pty */
/* realtime: further behind than this, re-anchor: catching up in a burst would bunch the
 * firmware's replies together */
#define LAG_LIMIT_NS 5000000LL
/* realtime: behind wall time by more than this is reported (a status line when it is
 * over), so that a late reply can be laid at the emulator's door rather than the firmware's */
#define LAG_REPORT_NS 1000000LL
/* realtime: ppoll() to this long before the AVR's next event, then spin (a wait wakes up to
 * tens of us late on a busy machine, even with a timer slack of 1 ns) */
#define SPIN_NS 25000LL
/* realtime, AVR awake: the pty read and the pacing at most this far apart, emulated */
#define CHECK_US 50u
/* realtime, AVR awake: emulated time may run this far ahead of wall time before it waits
 * (in ppoll(), no spin: busy firmware would have it spin most of the time). Its output
 * still goes out on time: the pacer holds emulated time until it is due. */
#define AWAKE_AHEAD_NS 200000LL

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

/* Realtime: the emulated cycle that is due at wall time t */
static avr_cycle_count_t cycle_at(const struct vmcu_pace *p, int64_t t)
{
	int64_t ns = t - p->anchor_wall_ns;
	if (ns <= 0)
		return p->anchor_cycle;
	return p->anchor_cycle +
	       (avr_cycle_count_t)((unsigned __int128)ns * p->avr->frequency / 1000000000u);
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
static void lockstep_burst(struct vmcu_pace *p)
{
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

static void extint_tune(struct vmcu_pace *p);

/* Realtime: an episode of emulated time behind wall time by more than LAG_REPORT_NS gets
 * one "lag" status line once it is over, with its wall times on CLOCK_MONOTONIC (the clock
 * of the bench's perf_counter): {"event":"lag","from_s":12.345678,"to_s":12.351234,
 * "max_ms":3.2}; with -v a line on stderr too. */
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
	if (!p->lag_from_ns)
		return;
	double from = p->lag_from_ns / 1e9, to = now_ns() / 1e9, ms = p->lag_max_ns / 1e6;
	status_event("lag", ",\"from_s\":%.6f,\"to_s\":%.6f,\"max_ms\":%.3f", from, to, ms);
	if (log_verbose())
		msg("behind real time by up to %.3f ms from %.6f to %.6f s", ms, from, to);
	p->lag_from_ns = p->lag_max_ns = 0;
}

/* Realtime: further behind than LAG_LIMIT_NS, start again from now (counted). */
static void check_lag(struct vmcu_pace *p, int64_t ahead)
{
	track_lag(p, ahead);
	if (ahead >= -LAG_LIMIT_NS)
		return;
	p->lag_events++;
	if (log_verbose())
		msg("fell behind real time by %.1f ms at %.3f s emulated", -ahead / 1e6,
		    (double)p->avr->cycle / p->avr->frequency);
	pace_reanchor(p);
}

/* Realtime: serve the pty once. Asleep between cycles from and end, input goes into the
 * UART at the emulated cycle its arrival is due at (from if that is earlier, end - 1 at
 * most); returns the cycle it went in at, or 0 if none did. */
static avr_cycle_count_t serve(struct vmcu_pace *p, int asleep, avr_cycle_count_t from,
                               avr_cycle_count_t end)
{
	avr_t *avr = p->avr;
	uint64_t rx = p->pty->rx_bytes;
	if (asleep) {
		avr_cycle_count_t c = cycle_at(p, now_ns());
		avr->cycle = c < from ? from : c >= end ? end - 1 : c;
	}
	pty_pump(p->pty);
	avr_cycle_count_t at = p->pty->rx_bytes != rx ? avr->cycle : 0;
	if (asleep)
		avr->cycle = from; /* sleep_realtime() sets the cycle the sleep ends at */
	return at;
}

/* Realtime: wait until emulated cycle `until` is due, serving the pty meanwhile: ppoll()
 * to SPIN_NS before it, then (spin) spin. Asleep (from: the cycle now), input ends the
 * wait; the cycle it went in at is returned, 0 if none. */
static avr_cycle_count_t wait_due(struct vmcu_pace *p, int asleep, avr_cycle_count_t from,
                                  avr_cycle_count_t until, int spin)
{
	for (;;) {
		int64_t a = ahead_ns(p, until);
		check_lag(p, a);
		if (a <= 0 || sig_stop() || p->pty->reset_request)
			return 0;
		if (a > SPIN_NS || !spin) {
			int64_t t = spin ? a - SPIN_NS : a;
			pty_wait(p->pty, p->avr->gdb && t > 10000000 ? 10000000 : t);
		}
		if (p->avr->gdb)
			avr_gdb_processor(p->avr, 0);
		avr_cycle_count_t at = serve(p, asleep, from, until);
		if (at && asleep)
			return at;
	}
}

/* Realtime, the AVR asleep from its cycle now until 1 + how_long later (simavr adds that
 * when this returns): wait for then, or less if input comes. */
static void sleep_realtime(struct vmcu_pace *p, avr_cycle_count_t how_long)
{
	avr_t *avr = p->avr;
	avr_cycle_count_t from = avr->cycle, end = from + 1 + how_long;
	/* bytes queued for the UART's FIFO (it was full), bytes for the host */
	avr_cycle_count_t at = 0;
	if (pty_rx_count(p->pty) || pty_tx_count(p->pty))
		at = serve(p, 1, from, end);
	/* with no cycle timer due at its end (simavr sleeps 1000 cycles at most), nothing
	 * happens then that needs to be on time to the us: no spin */
	const avr_cycle_timer_slot_p next = avr->cycle_timers.timer;
	int spin = next && next->when <= end;
	if (!at)
		at = wait_due(p, 1, from, end, spin);
	avr_cycle_count_t woke = at ? (at > from ? at : from + 1) : end;
	p->sleep_cycles += woke - from;
	avr->cycle = woke - 1 - how_long; /* simavr's 1 + how_long brings it to woke */
	p->next_check = woke + p->check_period;
}

void pace_check(struct vmcu_pace *p)
{
	avr_t *avr = p->avr;
	p->next_check = avr->cycle + p->check_period;
	if (avr->gdb)
		avr_gdb_processor(avr, 0);
	extint_tune(p);
	serve(p, 0, 0, 0);
	int64_t a = ahead_ns(p, avr->cycle);
	check_lag(p, a);
	if (a > AWAKE_AHEAD_NS)
		wait_due(p, 0, 0, avr->cycle, 0);
}

/* The pty bridge's callback. Lockstep: input may start a step. Realtime: output waits for
 * the wall time of its emulated cycle, so that the host sees it no earlier than a board's. */
static void on_pty_event(void *pace, enum pty_event event)
{
	struct vmcu_pace *p = pace;
	if (p->mode == MODE_LOCKSTEP && event == PTY_INPUT)
		lockstep_burst(p);
	else if (p->mode == MODE_REALTIME && event == PTY_OUTPUT)
		wait_due(p, 0, 0, p->avr->cycle, 1);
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
	return when + p->io_period;
}

static void io_reset(avr_io_t *port)
{
	struct vmcu_pace *p = (struct vmcu_pace *)port;
	/* every reset (ours, the watchdog's) empties the cycle-timer pool */
	if (p->mode == MODE_LOCKSTEP)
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
	p->check_period = avr_usec_to_cycles(avr, CHECK_US);
	p->next_check = p->mode == MODE_REALTIME ? 0 : UINT64_MAX;
	p->io = (avr_io_t){.kind = "hil-vmcu", .reset = io_reset};
	avr_register_io(avr, &p->io);
	io_reset(&p->io);
	find_extint(p);
	pty->on_event = on_pty_event;
	pty->ctx = p;
	return p;
}

void pace_start(struct vmcu_pace *p)
{
	p->avr->custom.data = p;
	p->avr->sleep = sleep_cb;
	/* realtime: the waits end when asked, not up to 50 us later (the default slack) */
	if (p->mode == MODE_REALTIME)
		prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL);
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
	if (p->mode == MODE_REALTIME) {
		sleep_realtime(p, how_long);
		return;
	}
	p->sleep_cycles += how_long + 1;
	/* This runs at every cycle timer while the AVR sleeps, which can be every few cycles:
	 * no system call here unless there is something to do; io_timer reads the pty. */
	if (pty_tx_count(p->pty))
		pty_pump(p->pty);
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
