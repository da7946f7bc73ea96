/*
 * hil-vmcu: the virtual MCU of hil-bench.
 *
 * Runs an AVR firmware ELF (or a bootloader HEX) in libsimavr and bridges its UART0 to a
 * pseudo-terminal, so that the bench (or avrdude, or any serial tool) talks to it exactly
 * as to a board on a serial port.
 *
 * Single-threaded on purpose: the pty is served from the simulation loop itself (a cycle
 * timer every IO_PERIOD_US of emulated time, and the AVR's sleep callback), so the UART
 * IRQs are only ever raised from the thread that runs the core. simavr's own uart_pty part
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
 * Exit status: 0 stopped by --cycles; 128 + n stopped by signal n (130 SIGINT, 143 SIGTERM,
 * 129 SIGHUP), as a shell reports a process killed by it; 1 run-time failure (pty); 2 bad
 * usage or the firmware cannot be loaded; 3 the firmware crashed; 4 the firmware halted
 * (sleep with interrupts disabled). The last line on stderr says why; before it, one
 * line reports the emulated cycles and the speed relative to real time.
 *
 * The parts of the program, and the state they share, are listed in vmcu.h.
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
#include "vmcu_pace.h"
#include "vmcu_prof.h"
#include "vmcu_pty.h"

#define OP_SLEEP  0x9588u
#define OP_ERASED 0xffffu

struct vmcu g = {
	.mode = -1, /* default: lockstep, realtime with a bootloader */
	.reset_on_open = -1,
	.step_ms = 10.0,
};

static avr_vcd_t vcd;
static int vcd_on;
static int parked; /* bootloader mode, empty application: nothing runs until a reset */
static uint64_t resets;
static int64_t wall0_ns;
static char last_error[256];
static int crash_pending;

/* ------------------------------------------------------------------ messages */

void msg(const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	fputs("hil-vmcu: ", stderr);
	vfprintf(stderr, fmt, ap);
	fputc('\n', stderr);
	va_end(ap);
}

void die(int code, const char *fmt, ...)
{
	char line[512];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(line, sizeof(line), fmt, ap);
	va_end(ap);
	cleanup_link();
	fprintf(stderr, "hil-vmcu: error: %s\n", line);
	exit(code);
}

/* simavr's log messages: keep the last error (for the crash message), show on -v. */
static void logger(avr_t *avr, const int level, const char *fmt, va_list ap)
{
	(void)avr;
	char line[256];
	vsnprintf(line, sizeof(line), fmt, ap);
	/* strip colour escapes and the newline */
	char clean[256];
	size_t n = 0;
	for (const char *p = line; *p && n + 1 < sizeof(clean); p++) {
		if (*p == '\033') {
			while (*p && *p != 'm')
				p++;
			if (!*p)
				break;
			continue;
		}
		if (*p == '\n' || *p == '\r')
			continue;
		clean[n++] = *p;
	}
	while (n && clean[n - 1] == ' ')
		n--;
	clean[n] = 0;
	if (!n)
		return;
	const char *text = clean;
	if (strncmp(text, "CORE: *** ", 10) == 0)
		text += 10;
	/* keep the first error: the cause; "avr_sadly_crashed" and repeats follow it */
	if (level <= LOG_ERROR && !last_error[0] && strcmp(text, "avr_sadly_crashed") != 0)
		snprintf(last_error, sizeof(last_error), "%s", text);
	/* simavr only logs an invalid opcode and carries on: a real AVR would not */
	if (level <= LOG_ERROR && strstr(text, "Invalid Opcode"))
		crash_pending = 1;
	if (g.verbose || level <= LOG_ERROR)
		fprintf(stderr, "hil-vmcu: simavr: %s\n", clean);
}

static void setup_vcd(void)
{
	if (!g.vcd_path)
		return;
	if (avr_vcd_init(g.avr, g.vcd_path, &vcd, 1000) != 0)
		die(EXIT_USAGE, "cannot open VCD file %s", g.vcd_path);
	avr_vcd_add_signal(&vcd, g.uart->io.irq + UART_IRQ_OUTPUT, 8, "uart0_tx");
	avr_vcd_add_signal(&vcd, g.uart->io.irq + UART_IRQ_INPUT, 8, "uart0_rx");
	const char ports[] = "BCD";
	for (int i = 0; ports[i]; i++) {
		avr_irq_t *irq =
			avr_io_getirq(g.avr, AVR_IOCTL_IOPORT_GETIRQ(ports[i]), IOPORT_IRQ_PIN_ALL);
		char name[8] = "portX";
		name[4] = ports[i];
		if (irq)
			avr_vcd_add_signal(&vcd, irq, 8, name);
	}
	avr_vcd_start(&vcd);
	vcd_on = 1;
}

static void external_reset(void)
{
	avr_reset(g.avr); /* also re-arms our pty timer (io_reset) */
	g.avr->pc = g.avr->reset_pc;
	if (g.avr->state == cpu_Sleeping)
		g.avr->state = cpu_Running;
	if (g.avr->reset_flags.extrf.reg)
		avr_regbit_set(g.avr, g.avr->reset_flags.extrf);
	uart_setup_flags();
	resets++;
	g.rx_release = 0;
	g.step_start = g.avr->cycle;
	if (g.verbose)
		msg("external reset (MCUSR.EXTRF set)");
}

static void report(void)
{
	avr_cycle_count_t c = g.avr ? g.avr->cycle : 0;
	double emu = g.avr ? (double)c / g.avr->frequency : 0.0;
	double wall = (double)(now_ns() - wall0_ns) / 1e9;
	double awake = c > g.sleep_cycles ? (double)(c - g.sleep_cycles) : 0.0;
	char extra[160] = "", baud[32] = "";
	unsigned long bps = uart0_baud();
	if (bps)
		snprintf(baud, sizeof(baud), " at %lu baud", bps);
	if (g.mode == MODE_LOCKSTEP)
		snprintf(extra, sizeof(extra), ", stopped %.3f s waiting for input",
		         (double)g.frozen_ns / 1e9);
	else if (g.lag_events)
		snprintf(extra, sizeof(extra), ", fell behind real time %" PRIu64 " times", g.lag_events);
	fprintf(stderr,
	        "hil-vmcu: ran %" PRIu64 " cycles (%.6f s emulated) in %.3f s: %.2fx real time, "
	        "%.1f M cycles/s, %.0f%% awake, %.1f M awake cycles/s, rx %" PRIu64 " tx %" PRIu64
	        " bytes%s [%s%s]\n",
	        (uint64_t)c, emu, wall, wall > 0 ? emu / wall : 0.0,
	        wall > 0 ? (double)c / wall / 1e6 : 0.0, c ? 100.0 * awake / (double)c : 0.0,
	        wall > 0 ? awake / wall / 1e6 : 0.0, g.rx_bytes, g.tx_bytes, baud,
	        g.mode == MODE_LOCKSTEP ? "lockstep" : "realtime", extra);
}

static void finish(int code, const char *fmt, ...) __attribute__((noreturn, format(printf, 2, 3)));
static void finish(int code, const char *fmt, ...)
{
	pump_io(); /* last bytes out */
	close_profile();
	report();
	if (g.flash_out && g.avr && g.avr->flash)
		write_flash_hex(g.flash_out);
	if (vcd_on)
		avr_vcd_close(&vcd);
	cleanup_link();
	if (fmt) {
		char line[512];
		va_list ap;
		va_start(ap, fmt);
		vsnprintf(line, sizeof(line), fmt, ap);
		va_end(ap);
		int failed = code != EXIT_STOPPED && code < EXIT_SIGNAL;
		fprintf(stderr, "hil-vmcu: %s%s\n", failed ? "error: " : "", line);
	}
	fflush(stderr);
	_exit(code);
}

/* With a GDB server, a crash stops the AVR for gdb to look at instead of ending the run
 * (simavr does the same for the crashes it detects itself). */
static void halt_for_gdb(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void halt_for_gdb(const char *fmt, ...)
{
	char line[300];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(line, sizeof(line), fmt, ap);
	va_end(ap);
	msg("firmware crashed (%s): halted for gdb on port %d", line, g.gdb_port);
	avr_sadly_crashed(g.avr, 5 /* SIGTRAP */);
}

int main(int argc, char **argv)
{
	parse_args(argc, argv);
	avr_global_logger_set(logger);

	/* simavr prints chatter on stdout: keep stdout for nobody but us */
	int null = open("/dev/null", O_WRONLY);
	if (null >= 0 && !g.verbose) {
		fflush(stdout);
		dup2(null, STDOUT_FILENO);
	}
	if (null >= 0)
		close(null);

	load_firmware();
	find_uart();
	setup_pacing();
	setup_vcd();
	setup_profile();
	if (g.bootloader && g.avr->reset_flags.extrf.reg)
		avr_regbit_set(g.avr, g.avr->reset_flags.extrf); /* as after a DTR pulse */

	setup_signals();

	open_pty();
	if (g.gdb_port)
		start_gdb();
	g.avr->sleep = sleep_cb; /* after avr_gdb_init, which installs its own */
	make_link();
	msg("%s at %" PRIu32 " Hz, %s, UART0 on %s%s%s%s", g.mcu, g.freq,
	    g.mode == MODE_LOCKSTEP ? "lockstep" : "realtime", pty_name(), g.link ? " (link " : "",
	    g.link ? g.link : "", g.link ? ")" : "");

	wall0_ns = now_ns();
	reanchor();
	const uint8_t *flash = g.avr->flash;
	for (;;) {
		if (g.stop_signal)
			finish(EXIT_SIGNAL + g.stop_signal, "stopped by signal %d", (int)g.stop_signal);
		if (g.reset_pending) {
			g.reset_pending = 0;
			parked = 0;
			external_reset();
			if (g.mode == MODE_REALTIME)
				reanchor();
		}
		if (parked) {
			wait_io(20000000);
			pump_io();
			pty_rx_discard(); /* nobody is listening */
			continue;
		}
		avr_flashaddr_t pc = g.avr->pc;
		if (g.avr->state == cpu_Running) {
			if (pc + 1 > g.avr->flashend)
				finish(EXIT_CRASHED, "firmware crashed: PC 0x%04x is outside the flash", pc);
			uint16_t op = (uint16_t)(flash[pc] | (flash[pc + 1] << 8));
			if (op == OP_ERASED) {
				if (g.boot_base && pc == 0) {
					/* The bootloader started an empty application. A real board runs
					 * through the erased flash into the bootloader again, each time
					 * with two more bytes on the stack, until the stack runs into the
					 * I/O registers; in practice it does nothing until the next
					 * reset, and so does this one. */
					parked = 1;
					if (g.verbose)
						msg("the application flash is empty: idle until the next reset");
					continue;
				}
				if (g.gdb_port) {
					halt_for_gdb("jumped into erased flash at PC 0x%04x", pc);
					continue;
				}
				finish(EXIT_CRASHED,
				       "firmware crashed: jumped into erased flash at PC 0x%04x after %" PRIu64
				       " cycles",
				       pc, (uint64_t)g.avr->cycle);
			}
			if (op == OP_SLEEP && !g.avr->sreg[S_I])
				finish(EXIT_HALTED,
				       "firmware halted: sleep with interrupts disabled at PC 0x%04x after %" PRIu64
				       " cycles",
				       pc, (uint64_t)g.avr->cycle);
		}
		int state = avr_run(g.avr);
		if (crash_pending && g.gdb_port) {
			crash_pending = 0;
			halt_for_gdb("%s", last_error);
			last_error[0] = 0;
			continue;
		}
		if (state == cpu_Crashed || crash_pending)
			finish(EXIT_CRASHED, "firmware crashed at PC 0x%04x after %" PRIu64 " cycles%s%s", pc,
			       (uint64_t)g.avr->cycle, last_error[0] ? ": " : "", last_error);
		if (state == cpu_Done)
			finish(EXIT_HALTED, "firmware stopped at PC 0x%04x after %" PRIu64 " cycles", pc,
			       (uint64_t)g.avr->cycle);
		if (g.cycle_limit && g.avr->cycle >= g.cycle_limit)
			finish(EXIT_STOPPED, "stopped after %" PRIu64 " cycles (--cycles)",
			       (uint64_t)g.avr->cycle);
	}
}
