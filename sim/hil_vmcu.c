/*
 * hil-vmcu: the virtual MCU of hil-bench.
 *
 * Runs an AVR firmware ELF (or a bootloader HEX) in libsimavr and bridges its UART0 to a
 * pseudo-terminal, so that the bench (or avrdude, or any serial tool) talks to it exactly
 * as to a board on a serial port.
 *
 * Single-threaded on purpose: the pty is served from the simulation loop itself (the pacer's
 * timer and the AVR's sleep callback, vmcu_pace.c), so the UART IRQs are only ever raised
 * from the thread that runs the core. simavr's own uart_pty part
 * raises them from a second thread, keeps its pty's slave end open (no way to see a client
 * open or close it) and puts a fixed /tmp symlink; none of which suits a bench.
 *
 * Time modes (see docs/vmcu.md):
 *   realtime  emulated time is paced to wall time, busy or asleep.
 *   lockstep  never paced: emulated time runs as fast as the host allows, in steps. Each
 *             burst of bytes from the host starts a step (--step-ms, default 10 ms, the
 *             bench's period), at the end of the previous one or later; when the step is
 *             over and the AVR sleeps with its UART idle, emulated time stops until the next
 *             byte arrives. So the firmware sees the host's frames exactly one step apart
 *             (unless it is still busy), and its timers never run on between frames.
 *
 * Exit status: vmcu.h's table (VMCU_EXITS). The last line on stderr says why; before it, one
 * line reports the emulated cycles and the speed relative to real time. The same, for a
 * program, as JSON status lines on --status-fd (docs/vmcu.md).
 *
 * The parts of the program are listed in vmcu.h.
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <inttypes.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_vcd_file.h"

#include "vmcu.h"
#include "vmcu_args.h"
#include "vmcu_gdb.h"
#include "vmcu_load.h"
#include "vmcu_log.h"
#include "vmcu_pace.h"
#include "vmcu_prof.h"
#include "vmcu_pty.h"
#include "vmcu_sig.h"

#define OP_SLEEP  0x9588u
#define OP_ERASED 0xffffu

/* The board: the parts, and what main keeps of the run. */
struct vmcu {
	const struct vmcu_opts *opts;
	struct vmcu_board board;
	avr_t *avr;
	struct vmcu_pty *pty;
	struct vmcu_pace *pace;
	struct vmcu_prof *prof;
	avr_vcd_t vcd;
	int vcd_on;
	int parked; /* bootloader mode, empty application: nothing runs until a reset */
	uint64_t resets;
	int64_t wall0_ns;
};

static void setup_vcd(struct vmcu *v)
{
	if (!v->opts->vcd_path)
		return;
	if (avr_vcd_init(v->avr, v->opts->vcd_path, &v->vcd, 1000) != 0)
		die(EXIT_USAGE, "cannot open VCD file %s", v->opts->vcd_path);
	avr_vcd_add_signal(&v->vcd, v->pty->uart->io.irq + UART_IRQ_OUTPUT, 8, "uart0_tx");
	avr_vcd_add_signal(&v->vcd, v->pty->uart->io.irq + UART_IRQ_INPUT, 8, "uart0_rx");
	const char ports[] = "BCD";
	for (int i = 0; ports[i]; i++) {
		avr_irq_t *irq =
			avr_io_getirq(v->avr, AVR_IOCTL_IOPORT_GETIRQ(ports[i]), IOPORT_IRQ_PIN_ALL);
		char name[8] = "portX";
		name[4] = ports[i];
		if (irq)
			avr_vcd_add_signal(&v->vcd, irq, 8, name);
	}
	avr_vcd_start(&v->vcd);
	v->vcd_on = 1;
}

static void external_reset(struct vmcu *v)
{
	avr_t *avr = v->avr;
	avr_reset(avr); /* also re-arms the pacer's timer (its io reset hook) */
	avr->pc = avr->reset_pc;
	if (avr->state == cpu_Sleeping)
		avr->state = cpu_Running;
	if (avr->reset_flags.extrf.reg)
		avr_regbit_set(avr, avr->reset_flags.extrf);
	pty_reset(v->pty);
	v->resets++;
	pace_reset(v->pace);
	if (v->opts->verbose)
		msg("external reset (MCUSR.EXTRF set)");
}

/* The run's report: one line on stderr, and its numbers as the report status line. */
static void report(const struct vmcu *v)
{
	const struct vmcu_pace *pace = v->pace;
	const struct vmcu_pty *pty = v->pty;
	avr_cycle_count_t c = v->avr->cycle;
	double emu = (double)c / v->avr->frequency;
	double wall = (double)(now_ns() - v->wall0_ns) / 1e9;
	double awake = c > pace->sleep_cycles ? (double)(c - pace->sleep_cycles) : 0.0;
	double speed = wall > 0 ? emu / wall : 0.0;
	char extra[160] = "", baud[32] = "";
	unsigned long bps = pty_uart_baud(pty);
	if (bps)
		snprintf(baud, sizeof(baud), " at %lu baud", bps);
	if (v->opts->mode == MODE_LOCKSTEP)
		snprintf(extra, sizeof(extra), ", stopped %.3f s waiting for input",
		         (double)pace->frozen_ns / 1e9);
	else if (pace->lag_events)
		snprintf(extra, sizeof(extra), ", fell behind real time %" PRIu64 " times",
		         pace->lag_events);
	char line[512];
	snprintf(line, sizeof(line),
	         "ran %" PRIu64 " cycles (%.6f s emulated) in %.3f s: %.2fx real time, "
	         "%.1f M cycles/s, %.0f%% awake, %.1f M awake cycles/s, rx %" PRIu64 " tx %" PRIu64
	         " bytes%s [%s%s]",
	         (uint64_t)c, emu, wall, speed, wall > 0 ? (double)c / wall / 1e6 : 0.0,
	         c ? 100.0 * awake / (double)c : 0.0, wall > 0 ? awake / wall / 1e6 : 0.0,
	         pty->rx_bytes, pty->tx_bytes, baud, mode_name(v->opts->mode), extra);
	fprintf(stderr, "hil-vmcu: %s\n", line);
	char js[600];
	status_event("report",
	             ",\"cycles\":%" PRIu64 ",\"emulated_s\":%.6f,\"wall_s\":%.6f,\"speed\":%.4f,"
	             "\"awake_cycles\":%.0f,\"rx_bytes\":%" PRIu64 ",\"tx_bytes\":%" PRIu64
	             ",\"uart_baud\":%lu,\"mode\":\"%s\",\"frozen_s\":%.6f,\"lag_events\":%" PRIu64
	             ",\"resets\":%" PRIu64 ",\"line\":%s",
	             (uint64_t)c, emu, wall, speed, awake, pty->rx_bytes, pty->tx_bytes, bps,
	             mode_name(v->opts->mode), (double)pace->frozen_ns / 1e9, pace->lag_events,
	             v->resets, json_str(js, sizeof(js), line));
}

/* The end of the run: the last bytes out, the files written, the report, the last line. */
static void finish(struct vmcu *v, int code, const char *fmt, ...)
	__attribute__((noreturn, format(printf, 3, 4)));
static void finish(struct vmcu *v, int code, const char *fmt, ...)
{
	pty_pump(v->pty); /* last bytes out */
	prof_close(v->prof);
	report(v);
	if (v->opts->flash_out && v->avr->flash)
		write_flash_hex(v->avr, v->opts->flash_out);
	if (v->vcd_on)
		avr_vcd_close(&v->vcd);
	pty_remove_link(v->pty);
	char line[512];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(line, sizeof(line), fmt, ap);
	va_end(ap);
	int failed = code != EXIT_STOPPED && code < EXIT_SIGNAL;
	fprintf(stderr, "hil-vmcu: %s%s\n", failed ? "error: " : "", line);
	if (failed)
		status_error(code, line);
	fflush(stderr);
	_exit(code);
}

/* With a GDB server, a crash stops the AVR for gdb to look at instead of ending the run
 * (simavr does the same for the crashes it detects itself). */
static void halt_for_gdb(struct vmcu *v, const char *fmt, ...)
	__attribute__((format(printf, 2, 3)));
static void halt_for_gdb(struct vmcu *v, const char *fmt, ...)
{
	char line[300];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(line, sizeof(line), fmt, ap);
	va_end(ap);
	msg("firmware crashed (%s): halted for gdb on port %d", line, v->opts->gdb_port);
	avr_sadly_crashed(v->avr, 5 /* SIGTRAP */);
}

/* simavr prints chatter on stdout: keep stdout for nobody but us */
static void quiet_stdout(int verbose)
{
	int null = open("/dev/null", O_WRONLY);
	if (null >= 0 && !verbose) {
		fflush(stdout);
		dup2(null, STDOUT_FILENO);
	}
	if (null >= 0)
		close(null);
}

/* The parts, made and connected. */
static void setup(struct vmcu *v, int argc, char **argv)
{
	v->opts = parse_args(argc, argv);
	const struct vmcu_opts *o = v->opts;
	log_setup(o->verbose, o->status_fd);
	quiet_stdout(o->verbose);

	load_firmware(o, &v->board);
	v->avr = v->board.avr;
	v->pty = pty_open(o);
	log_on_exit(pty_remove_link, v->pty);
	pty_connect(v->pty, v->avr);
	v->pace = pace_setup(v->avr, v->pty, o);
	setup_vcd(v);
	v->prof = prof_open(v->avr, o->profile_path);
	if (o->bootloader && v->avr->reset_flags.extrf.reg)
		avr_regbit_set(v->avr, v->avr->reset_flags.extrf); /* as after a DTR pulse */

	sig_setup(o->gdb_port != 0);
	char gdb[80] = "null";
	if (o->gdb_port) {
		start_gdb(v->avr, o->gdb_host, o->gdb_port);
		snprintf(gdb, sizeof(gdb), "\"%s:%d\"", o->gdb_host, o->gdb_port);
	}
	pace_start(v->pace);
	pty_make_link(v->pty);
	msg("%s at %" PRIu32 " Hz, %s, UART0 on %s%s%s%s", v->board.mcu, v->board.freq,
	    mode_name(o->mode), pty_name(v->pty), o->link ? " (link " : "", o->link ? o->link : "",
	    o->link ? ")" : "");
	char port[300], link[600], mcu[64];
	status_event("ready",
	             ",\"port\":%s,\"link\":%s,\"mcu\":%s,\"clock_hz\":%" PRIu32
	             ",\"mode\":\"%s\",\"baud\":%lu,\"gdb\":%s,\"pid\":%ld",
	             json_str(port, sizeof(port), pty_name(v->pty)),
	             o->link ? json_str(link, sizeof(link), o->link) : "null",
	             json_str(mcu, sizeof(mcu), v->board.mcu), v->board.freq, mode_name(o->mode),
	             o->baud, gdb, (long)getpid());
}

/* Before an instruction: the checks a real AVR would fail on, that simavr does not make. */
static void check_instruction(struct vmcu *v)
{
	avr_t *avr = v->avr;
	avr_flashaddr_t pc = avr->pc;
	if (pc + 1 > avr->flashend)
		finish(v, EXIT_CRASHED, "firmware crashed: PC 0x%04x is outside the flash", pc);
	uint16_t op = (uint16_t)(avr->flash[pc] | (avr->flash[pc + 1] << 8));
	if (op == OP_ERASED) {
		if (v->board.boot_base && pc == 0) {
			/* The bootloader started an empty application. A real board runs through the
			 * erased flash into the bootloader again, each time with two more bytes on the
			 * stack, until the stack runs into the I/O registers; in practice it does
			 * nothing until the next reset, and so does this one. */
			v->parked = 1;
			if (v->opts->verbose)
				msg("the application flash is empty: idle until the next reset");
			return;
		}
		if (v->opts->gdb_port) {
			halt_for_gdb(v, "jumped into erased flash at PC 0x%04x", pc);
			return;
		}
		finish(v, EXIT_CRASHED,
		       "firmware crashed: jumped into erased flash at PC 0x%04x after %" PRIu64 " cycles",
		       pc, (uint64_t)avr->cycle);
	}
	if (op == OP_SLEEP && !avr->sreg[S_I])
		finish(v, EXIT_HALTED,
		       "firmware halted: sleep with interrupts disabled at PC 0x%04x after %" PRIu64
		       " cycles",
		       pc, (uint64_t)avr->cycle);
}

int main(int argc, char **argv)
{
	static struct vmcu board; /* large (the VCD's buffers): not on the stack */
	struct vmcu *v = &board;
	setup(v, argc, argv);
	avr_t *avr = v->avr;
	v->wall0_ns = now_ns();
	pace_reanchor(v->pace);
	for (;;) {
		if (sig_stop())
			finish(v, EXIT_SIGNAL + sig_stop(), "stopped by signal %d", sig_stop());
		if (v->pty->reset_request) {
			v->pty->reset_request = 0;
			v->parked = 0;
			external_reset(v);
		}
		if (v->parked) {
			pty_wait(v->pty, 20000000);
			pty_pump(v->pty);
			pty_rx_discard(v->pty); /* nobody is listening */
			continue;
		}
		avr_flashaddr_t pc = avr->pc;
		if (avr->state == cpu_Running) {
			check_instruction(v);
			if (v->parked || avr->state != cpu_Running)
				continue;
		}
		if (avr->cycle >= v->pace->next_check)
			pace_check(v->pace);
		int state = avr_run(avr);
		if (log_crash_pending() && v->opts->gdb_port) {
			halt_for_gdb(v, "%s", log_simavr_error());
			log_crash_handled();
			continue;
		}
		if (state == cpu_Crashed || log_crash_pending())
			finish(v, EXIT_CRASHED, "firmware crashed at PC 0x%04x after %" PRIu64 " cycles%s%s",
			       pc, (uint64_t)avr->cycle, log_simavr_error()[0] ? ": " : "", log_simavr_error());
		if (state == cpu_Done)
			finish(v, EXIT_HALTED, "firmware stopped at PC 0x%04x after %" PRIu64 " cycles", pc,
			       (uint64_t)avr->cycle);
		if (v->opts->cycle_limit && avr->cycle >= v->opts->cycle_limit)
			finish(v, EXIT_STOPPED, "stopped after %" PRIu64 " cycles (--cycles)",
			       (uint64_t)avr->cycle);
	}
}
