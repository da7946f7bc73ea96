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
 * Exit status: 0 stopped by SIGINT/SIGTERM/SIGHUP or --cycles; 1 run-time failure (pty);
 * 2 bad usage or the firmware cannot be loaded; 3 the firmware crashed; 4 the firmware
 * halted (sleep with interrupts disabled). The last line on stderr says why; before it, one
 * line reports the emulated cycles and the speed relative to real time.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <inttypes.h>
#include <limits.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_gdb.h"
#include "sim_time.h"
#include "sim_vcd_file.h"

DEFINE_FIFO(uint16_t, uart_fifo);

enum {
	EXIT_STOPPED = 0,
	EXIT_RUNTIME = 1,
	EXIT_USAGE = 2,
	EXIT_CRASHED = 3,
	EXIT_HALTED = 4,
};

enum { MODE_REALTIME, MODE_LOCKSTEP };

#define IO_PERIOD_US 100u       /* emulated time between two services of the pty */
#define LAG_LIMIT_NS 250000000LL /* realtime: further behind than this, re-anchor */
#define PACE_SLACK_NS 500000LL   /* realtime: wait only when this far ahead of wall time
                                  * (each wait oversleeps by ~60 us; PWM timers make the
                                  * AVR's sleeps as short as 128 us) */
#define QSIZE 65536u            /* power of two */
#define OP_SLEEP 0x9588u
#define OP_ERASED 0xffffu

typedef struct {
	uint8_t buf[QSIZE];
	uint32_t head, tail; /* free-running; count = head - tail */
} queue_t;

static uint32_t q_count(const queue_t *q) { return q->head - q->tail; }
static uint32_t q_room(const queue_t *q) { return QSIZE - q_count(q); }
static void q_put(queue_t *q, uint8_t b)
{
	if (q_room(q)) {
		q->buf[q->head % QSIZE] = b;
		q->head++;
	}
}

static struct {
	/* options */
	const char *elf, *bootloader, *mcu, *link, *vcd_path, *flash_out;
	uint32_t freq;
	int mode;
	int gdb_port;
	int reset_on_open; /* -1: default (on with a bootloader) */
	int verbose;
	double step_ms;
	uint64_t cycle_limit;

	/* simulation */
	avr_t *avr;
	avr_uart_t *uart;
	avr_extint_t *extint;
	int extint_strict[2];
	avr_io_t io; /* our own module: its reset hook re-arms the pty timer */
	avr_vcd_t vcd;
	int vcd_on;
	uint32_t boot_base; /* bootloader start (byte address), 0 without one */
	avr_cycle_count_t io_period, step, last_rx_cycle;
	avr_cycle_count_t step_start; /* lockstep: emulated start of the current step */

	/* pty */
	int master;
	char slave[128];
	int client; /* a client has the slave end open */
	avr_cycle_count_t rx_release; /* lockstep: no input into the UART before this cycle */
	queue_t rxq, txq;
	uint64_t rx_bytes, tx_bytes, tx_dropped;

	/* control */
	int sigpipe[2];
	volatile sig_atomic_t stop_signal;
	int reset_pending;
	int parked; /* bootloader mode, empty application: nothing runs until a reset */
	uint64_t resets;

	/* timing */
	int64_t wall0_ns, anchor_wall_ns;
	avr_cycle_count_t anchor_cycle;
	uint64_t sleep_cycles, lag_events;
	int64_t frozen_ns;

	char last_error[256];
	int crash_pending;
} g = {
	.mode = -1, /* default: lockstep, realtime with a bootloader */
	.reset_on_open = -1,
	.step_ms = 10.0,
	.master = -1,
	.sigpipe = {-1, -1},
};

/* ------------------------------------------------------------------ messages */

static void die(int code, const char *fmt, ...) __attribute__((noreturn, format(printf, 2, 3)));

static void msg(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void msg(const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	fputs("hil-vmcu: ", stderr);
	vfprintf(stderr, fmt, ap);
	fputc('\n', stderr);
	va_end(ap);
}

static void cleanup_link(void);

static void die(int code, const char *fmt, ...)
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
	if (level <= LOG_ERROR && !g.last_error[0] && strcmp(text, "avr_sadly_crashed") != 0)
		snprintf(g.last_error, sizeof(g.last_error), "%s", text);
	/* simavr only logs an invalid opcode and carries on: a real AVR would not */
	if (level <= LOG_ERROR && strstr(text, "Invalid Opcode"))
		g.crash_pending = 1;
	if (g.verbose || level <= LOG_ERROR)
		fprintf(stderr, "hil-vmcu: simavr: %s\n", clean);
}

/* ------------------------------------------------------------------ time */

static int64_t now_ns(void)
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
	return cycles_to_ns(c - g.anchor_cycle) - (now_ns() - g.anchor_wall_ns);
}

static void reanchor(void)
{
	g.anchor_wall_ns = now_ns();
	g.anchor_cycle = g.avr->cycle;
}

/* ------------------------------------------------------------------ pty */

static void on_alarm(int sig)
{
	/* stuck in simavr's GDB server (it waits in accept() for gdb to come back) */
	static const char line[] = "hil-vmcu: stopped while the GDB server waited for gdb\n";
	(void)sig;
	cleanup_link();
	ssize_t r = write(STDERR_FILENO, line, sizeof(line) - 1);
	(void)r;
	_exit(EXIT_STOPPED);
}

static void on_signal(int sig)
{
	char c = sig == SIGUSR1 ? 'r' : 's';
	if (sig != SIGUSR1) {
		g.stop_signal = sig;
		if (g.gdb_port)
			alarm(1);
	}
	ssize_t r = write(g.sigpipe[1], &c, 1);
	(void)r;
}

static void drain_sigpipe(void)
{
	char buf[64];
	ssize_t n;
	while ((n = read(g.sigpipe[0], buf, sizeof(buf))) > 0)
		for (ssize_t i = 0; i < n; i++)
			if (buf[i] == 'r')
				g.reset_pending = 1;
}

static void set_nonblock(int fd)
{
	int fl = fcntl(fd, F_GETFL);
	if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0)
		die(EXIT_RUNTIME, "fcntl: %s", strerror(errno));
}

static void open_pty(void)
{
	int m, s;
	if (openpty(&m, &s, g.slave, NULL, NULL) < 0)
		die(EXIT_RUNTIME, "cannot create a pty: %s", strerror(errno));
	/* Raw on both ends, before any traffic: no echo, no CR/LF translation, no signals. The
	 * line settings belong to the pty and survive clients opening and closing it. */
	struct termios tio;
	if (tcgetattr(s, &tio) == 0) {
		cfmakeraw(&tio);
		tio.c_cflag |= CLOCAL | CREAD;
		tcsetattr(s, TCSANOW, &tio);
	}
	if (tcgetattr(m, &tio) == 0) {
		cfmakeraw(&tio);
		tcsetattr(m, TCSANOW, &tio);
	}
	/* Close our slave end: with no client the master reads EIO (and polls POLLHUP), which
	 * is how a client opening the port (the DTR reset of a real board) is seen. */
	close(s);
	set_nonblock(m);
	g.master = m;
}

static void make_link(void)
{
	if (!g.link)
		return;
	struct stat st;
	if (lstat(g.link, &st) == 0 && !S_ISLNK(st.st_mode))
		die(EXIT_USAGE, "--link %s exists and is not a symlink; not replacing it", g.link);
	char tmp[PATH_MAX];
	snprintf(tmp, sizeof(tmp), "%s.%ld.tmp", g.link, (long)getpid());
	unlink(tmp);
	if (symlink(g.slave, tmp) != 0 || rename(tmp, g.link) != 0) {
		int e = errno;
		unlink(tmp);
		g.link = NULL;
		die(EXIT_USAGE, "cannot create the link: %s", strerror(e));
	}
}

static void cleanup_link(void)
{
	if (!g.link || !g.slave[0])
		return;
	char target[sizeof(g.slave)];
	ssize_t n = readlink(g.link, target, sizeof(target) - 1);
	if (n > 0) {
		target[n] = 0;
		if (strcmp(target, g.slave) == 0)
			unlink(g.link);
	}
	g.link = NULL;
}

static void client_event(int open)
{
	if (open == g.client)
		return;
	g.client = open;
	if (g.verbose)
		msg("client %s the port", open ? "opened" : "closed");
	if (open && g.reset_on_open)
		g.reset_pending = 1; /* the DTR pulse of a real board's auto-reset */
	if (!open) /* what it has sent is still delivered; what it did not read is lost */
		g.txq.tail = g.txq.head;
}

static avr_cycle_count_t release_timer(avr_t *avr, avr_cycle_count_t when, void *param);

/* Lockstep: bytes just came from the host. If they start a new burst (nothing of the last
 * one is still queued or being received), they start a new step: at the end of the current
 * step, or now if that is over. Only emulated time decides, so runs are repeatable; the
 * price is that a host must write each frame with one write(): a frame written in pieces,
 * the next piece after the UART has taken in the last, would be split by a step. */
static void lockstep_burst(void)
{
	avr_cycle_count_t now = g.avr->cycle;
	avr_cycle_count_t byte = g.uart && g.uart->cycles_per_byte ? g.uart->cycles_per_byte : 16000;
	if (q_count(&g.rxq) || (g.uart && !uart_fifo_isempty(&g.uart->input)) ||
	    now - g.last_rx_cycle < 2 * byte)
		return; /* the same burst, going on */
	avr_cycle_count_t start = g.step_start + g.step;
	if (start < now)
		start = now;
	g.step_start = start;
	g.rx_release = start;
	if (start > now)
		avr_cycle_timer_register(g.avr, start - now, release_timer, NULL);
}

/* Move bytes between the pty and the UART, without blocking. */
static void pump_io(void)
{
	/* pty -> queue; not while lockstep holds a burst back (the next one waits for it) */
	while (q_room(&g.rxq) >= 4096 && g.avr->cycle >= g.rx_release) {
		uint8_t buf[4096];
		ssize_t n = read(g.master, buf, sizeof(buf));
		if (n > 0) {
			client_event(1);
			if (g.mode == MODE_LOCKSTEP)
				lockstep_burst();
			for (ssize_t i = 0; i < n; i++)
				q_put(&g.rxq, buf[i]);
			continue;
		}
		if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK))
			client_event(1);
		else if (n < 0 && errno == EIO)
			client_event(0);
		else if (n < 0 && errno != EINTR)
			die(EXIT_RUNTIME, "pty read: %s", strerror(errno));
		break;
	}
	/* queue -> UART: only as much as its input FIFO takes (no loss, no overrun), and only
	 * once the receiver is on (after a reset, bytes wait for the firmware to start) */
	if (g.uart && q_count(&g.rxq) && g.avr->cycle >= g.rx_release && !g.reset_pending &&
	    avr_regbit_get(g.avr, g.uart->rxen)) {
		avr_irq_t *in = g.uart->io.irq + UART_IRQ_INPUT;
		while (q_count(&g.rxq) && !uart_fifo_isfull(&g.uart->input)) {
			uint8_t b = g.rxq.buf[g.rxq.tail % QSIZE];
			g.rxq.tail++;
			avr_raise_irq(in, b);
			g.rx_bytes++;
			g.last_rx_cycle = g.avr->cycle;
		}
	}
	/* queue -> pty */
	while (q_count(&g.txq)) {
		if (!g.client) { /* nobody listening: the bytes go nowhere, as on a board */
			g.tx_dropped += q_count(&g.txq);
			g.txq.tail = g.txq.head;
			break;
		}
		uint32_t start = g.txq.tail % QSIZE;
		uint32_t len = q_count(&g.txq);
		if (len > QSIZE - start)
			len = QSIZE - start;
		ssize_t n = write(g.master, g.txq.buf + start, len);
		if (n > 0) {
			g.txq.tail += (uint32_t)n;
			continue;
		}
		if (n < 0 && errno == EIO)
			client_event(0);
		else if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
			die(EXIT_RUNTIME, "pty write: %s", strerror(errno));
		break;
	}
}

/* Wait up to timeout_ns (<0: forever) for pty input, room for output, or a signal. */
static void wait_io(int64_t timeout_ns)
{
	struct pollfd fds[2];
	int n = 0;
	fds[n++] = (struct pollfd){.fd = g.sigpipe[0], .events = POLLIN};
	if (g.client) {
		short ev = 0;
		if (q_room(&g.rxq) >= 4096)
			ev |= POLLIN;
		if (q_count(&g.txq))
			ev |= POLLOUT;
		fds[n++] = (struct pollfd){.fd = g.master, .events = ev};
	} else if (timeout_ns < 0 || timeout_ns > 20000000) {
		timeout_ns = 20000000; /* no client: look for one every 20 ms */
	}
	struct timespec ts, *tsp = NULL;
	if (timeout_ns >= 0) {
		ts.tv_sec = (time_t)(timeout_ns / 1000000000LL);
		ts.tv_nsec = (long)(timeout_ns % 1000000000LL);
		tsp = &ts;
	}
	int r = ppoll(fds, (nfds_t)n, tsp, NULL);
	if (r > 0 && (fds[0].revents & POLLIN))
		drain_sigpipe();
}

/* ------------------------------------------------------------------ UART hooks */

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	g.tx_bytes++;
	if (!g.client) {
		g.tx_dropped++;
		return;
	}
	q_put(&g.txq, (uint8_t)value);
}

static void uart_setup_flags(void)
{
	/* No console printing of UART bytes, and no usleep when firmware polls UCSRnA (the
	 * POLL_SLEEP flag makes polling firmware, bootloaders included, very slow). */
	uint32_t f = 0;
	avr_ioctl(g.avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
	f &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
	avr_ioctl(g.avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
}

static int uart_tx_idle(void)
{
	if (!g.uart)
		return 1;
	/* UDRE is clear from the write of UDR until the byte has gone out */
	return avr_regbit_get(g.avr, g.uart->udrc.raised) != 0;
}

/* ------------------------------------------------------------------ pacing */

static void pace_realtime(avr_cycle_count_t target, int wake_on_input)
{
	for (;;) {
		int64_t a = ahead_ns(target);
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
		uint32_t before = q_count(&g.rxq);
		wait_io(a);
		pump_io();
		if (g.reset_pending || (wake_on_input && q_count(&g.rxq) != before))
			return;
	}
}

/* simavr 1.6 polls a level-triggered INT0/INT1 pin at every cycle while it is low, even
 * with the interrupt disabled (EIMSK), so a PWM output on PD2/PD3 (OC2B) makes sleeping
 * firmware ~10x slower to simulate. Keep its strict (repeating) level trigger only for the
 * INTs that are enabled. */
static void extint_tune(void)
{
	for (uint8_t n = 0; n < 2; n++) {
		int enabled = 0;
		if (g.extint)
			enabled = avr_regbit_get(g.avr, g.extint->eint[n].vector.enable) != 0;
		if (enabled != g.extint_strict[n]) {
			avr_extint_set_strict_lvl_trig(g.avr, n, (uint8_t)enabled);
			g.extint_strict[n] = enabled;
		}
	}
}

static avr_cycle_count_t io_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	(void)param;
	if (avr->gdb)
		avr_gdb_processor(avr, 0);
	pump_io();
	extint_tune();
	if (g.mode == MODE_REALTIME && ahead_ns(avr->cycle) > PACE_SLACK_NS)
		pace_realtime(avr->cycle, 1);
	return when + g.io_period;
}

static avr_cycle_count_t release_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	(void)avr;
	(void)when;
	(void)param;
	pump_io();
	return 0;
}

static void io_reset(avr_io_t *io)
{
	(void)io;
	/* every reset (ours, the watchdog's) empties the cycle-timer pool */
	avr_cycle_timer_register(g.avr, g.io_period, io_timer, NULL);
}

static int lockstep_idle(void)
{
	return q_count(&g.rxq) == 0 && (!g.uart || uart_fifo_isempty(&g.uart->input)) &&
	       uart_tx_idle() && g.avr->cycle >= g.step_start + g.step &&
	       !g.reset_pending && !g.stop_signal;
}

static void sleep_cb(avr_t *avr, avr_cycle_count_t how_long)
{
	g.sleep_cycles += how_long + 1;
	/* This runs at every cycle timer while the AVR sleeps, which can be every few cycles:
	 * no system call here unless there is something to do; io_timer reads the pty. */
	if (q_count(&g.txq))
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

/* ------------------------------------------------------------------ loading */

static const struct {
	const char *mcu;
	int arch;
} mcu_arch[] = {
	{"atmega328p", 5}, {"atmega328", 5}, {"atmega168p", 5}, {"atmega168", 5},
	{"atmega32", 5},   {"atmega16", 5},  {"atmega644p", 5}, {"atmega644", 5},
	{"atmega324p", 5}, {"atmega164p", 5}, {"atmega32u4", 5}, {"atmega169p", 5},
	{"atmega88", 4},   {"atmega88p", 4}, {"atmega48", 4},   {"atmega8", 4},
	{"atmega1280", 51}, {"atmega1281", 51}, {"atmega128", 51}, {"atmega1284p", 51},
	{"atmega2560", 6}, {"atmega2561", 6}, {"attiny85", 25}, {"attiny45", 25},
	{"attiny25", 25},  {"attiny84", 25}, {"attiny44", 25},  {"attiny2313", 25},
	{"attiny13", 25},
};

static int arch_of_mcu(const char *mcu)
{
	for (size_t i = 0; i < sizeof(mcu_arch) / sizeof(mcu_arch[0]); i++)
		if (strcmp(mcu_arch[i].mcu, mcu) == 0)
			return mcu_arch[i].arch;
	return -1;
}

/* Checks the ELF header; returns the AVR architecture number from e_flags. */
static int check_elf_header(const char *path)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		die(EXIT_USAGE, "cannot open ELF %s: %s", path, strerror(errno));
	uint8_t h[52];
	size_t n = fread(h, 1, sizeof(h), f);
	fclose(f);
	if (n < sizeof(h) || memcmp(h, "\177ELF", 4) != 0)
		die(EXIT_USAGE, "%s is not an ELF file", path);
	if (h[4] != 1 || h[5] != 1)
		die(EXIT_USAGE, "%s is not a 32-bit little-endian ELF (not built for an AVR)", path);
	unsigned machine = (unsigned)h[18] | ((unsigned)h[19] << 8);
	if (machine != 83) /* EM_AVR */
		die(EXIT_USAGE, "%s is not built for an AVR (ELF machine %u)", path, machine);
	uint32_t flags = (uint32_t)h[36] | ((uint32_t)h[37] << 8) | ((uint32_t)h[38] << 16) |
	                 ((uint32_t)h[39] << 24);
	return (int)(flags & 0x7f);
}

static elf_firmware_t fw; /* large: keep it off the stack */

static void load_elf(void)
{
	struct stat st;
	if (stat(g.elf, &st) != 0)
		die(EXIT_USAGE, "ELF not found: %s", g.elf);
	int arch = check_elf_header(g.elf);
	memset(&fw, 0, sizeof(fw));
	if (elf_read_firmware(g.elf, &fw) != 0)
		die(EXIT_USAGE, "cannot load ELF %s", g.elf);
	if (fw.mmcu[0] && g.mcu && strcmp(fw.mmcu, g.mcu) != 0)
		die(EXIT_USAGE, "%s is built for %s, not for %s", g.elf, fw.mmcu, g.mcu);
	if (!fw.mmcu[0]) {
		if (!g.mcu)
			die(EXIT_USAGE, "%s has no .mmcu section naming its MCU: give --mcu", g.elf);
		int want = arch_of_mcu(g.mcu);
		if (want >= 0 && arch != want)
			die(EXIT_USAGE, "%s is built for AVR architecture avr%d, not for %s (avr%d)",
			    g.elf, arch, g.mcu, want);
		snprintf(fw.mmcu, sizeof(fw.mmcu), "%s", g.mcu);
	}
	if (fw.frequency && g.freq && fw.frequency != g.freq)
		die(EXIT_USAGE, "%s is built for %" PRIu32 " Hz, not for %" PRIu32 " Hz", g.elf,
		    fw.frequency, g.freq);
	if (!fw.frequency) {
		if (!g.freq)
			die(EXIT_USAGE, "%s has no .mmcu section giving its clock: give --freq", g.elf);
		fw.frequency = g.freq;
	}
	g.mcu = fw.mmcu;
	g.freq = fw.frequency;
}

static void check_elf_fits(void)
{
	if ((uint64_t)fw.flashbase + fw.flashsize > (uint64_t)g.avr->flashend + 1)
		die(EXIT_USAGE, "%s has %" PRIu32 " bytes of code, more than the %" PRIu32
		    " bytes of flash of the %s", g.elf, fw.flashsize, g.avr->flashend + 1, g.mcu);
}

static void make_avr(void)
{
	g.avr = avr_make_mcu_by_name(g.mcu);
	if (!g.avr)
		die(EXIT_USAGE, "simavr does not know the MCU '%s'", g.mcu);
	avr_init(g.avr);
	g.avr->log = (uint8_t)(g.verbose ? LOG_TRACE : LOG_ERROR);
	g.avr->frequency = g.freq;
}

static int hexval(const char *p, int n)
{
	int v = 0;
	for (int i = 0; i < n; i++) {
		char c = p[i];
		int d = c >= '0' && c <= '9' ? c - '0'
		        : c >= 'A' && c <= 'F' ? c - 'A' + 10
		        : c >= 'a' && c <= 'f' ? c - 'a' + 10
		                               : -1;
		if (d < 0)
			return -1;
		v = v * 16 + d;
	}
	return v;
}

/* Intel HEX into flash (simavr's reader rejects the type 03 records Arduino's bootloaders
 * carry). Returns the lowest address written. */
static uint32_t load_ihex(const char *path)
{
	FILE *f = fopen(path, "r");
	if (!f)
		die(EXIT_USAGE, "cannot open %s: %s", path, strerror(errno));
	char line[600];
	uint32_t upper = 0, lowest = UINT32_MAX, lineno = 0;
	int done = 0;
	while (!done && fgets(line, sizeof(line), f)) {
		lineno++;
		size_t len = strcspn(line, "\r\n");
		if (len == 0)
			continue;
		int count = len >= 11 && line[0] == ':' ? hexval(line + 1, 2) : -1;
		if (count < 0 || len != (size_t)(11 + 2 * count))
			die(EXIT_USAGE, "%s:%" PRIu32 ": not an Intel HEX record", path, lineno);
		uint8_t rec[5 + 255];
		uint8_t sum = 0;
		for (int i = 0; i < 5 + count; i++) {
			int b = hexval(line + 1 + 2 * i, 2);
			if (b < 0)
				die(EXIT_USAGE, "%s:%" PRIu32 ": not an Intel HEX record", path, lineno);
			rec[i] = (uint8_t)b;
			sum = (uint8_t)(sum + b);
		}
		if (sum != 0)
			die(EXIT_USAGE, "%s:%" PRIu32 ": bad checksum", path, lineno);
		uint32_t addr = ((uint32_t)rec[1] << 8) | rec[2];
		switch (rec[3]) {
		case 0x00: {
			uint32_t a = upper + addr;
			if ((uint64_t)a + (uint32_t)count > (uint64_t)g.avr->flashend + 1)
				die(EXIT_USAGE, "%s does not fit in the flash of the %s", path, g.mcu);
			memcpy(g.avr->flash + a, rec + 4, (size_t)count);
			if (count && a < lowest)
				lowest = a;
			break;
		}
		case 0x01: done = 1; break;
		case 0x02: upper = (((uint32_t)rec[4] << 8) | rec[5]) << 4; break;
		case 0x04: upper = (((uint32_t)rec[4] << 8) | rec[5]) << 16; break;
		default: break; /* 03, 05: start address, meaningless on an AVR */
		}
	}
	fclose(f);
	if (lowest == UINT32_MAX)
		die(EXIT_USAGE, "%s holds no data", path);
	return lowest;
}

static void load_bootloader(void)
{
	struct stat st;
	if (stat(g.bootloader, &st) != 0)
		die(EXIT_USAGE, "bootloader HEX not found: %s", g.bootloader);
	uint32_t base = load_ihex(g.bootloader);
	if (base == 0)
		die(EXIT_USAGE, "%s does not look like a bootloader (it starts at 0)", g.bootloader);
	/* BOOTRST programmed: the reset vector is the bootloader's start */
	g.boot_base = base;
	g.avr->reset_pc = base;
	g.avr->pc = base;
	g.avr->codeend = g.avr->flashend;
}

static void write_flash_hex(const char *path)
{
	FILE *f = fopen(path, "w");
	if (!f) {
		msg("warning: cannot write %s: %s", path, strerror(errno));
		return;
	}
	uint32_t size = g.avr->flashend + 1, upper = 0;
	for (uint32_t a = 0; a < size; a += 16) {
		uint32_t len = size - a < 16 ? size - a : 16;
		int used = 0;
		for (uint32_t i = 0; i < len; i++)
			used |= g.avr->flash[a + i] != 0xff;
		if (!used)
			continue;
		if ((a >> 16) != upper) {
			upper = a >> 16;
			uint8_t sum = (uint8_t)(0x02 + 0x04 + (upper >> 8) + (upper & 0xff));
			fprintf(f, ":02000004%04X%02X\n", upper, (uint8_t)(0x100 - sum));
		}
		uint8_t sum = (uint8_t)(len + ((a >> 8) & 0xff) + (a & 0xff));
		fprintf(f, ":%02X%04X00", len, a & 0xffff);
		for (uint32_t i = 0; i < len; i++) {
			fprintf(f, "%02X", g.avr->flash[a + i]);
			sum = (uint8_t)(sum + g.avr->flash[a + i]);
		}
		fprintf(f, "%02X\n", (uint8_t)(0x100 - sum));
	}
	fputs(":00000001FF\n", f);
	fclose(f);
}

/* ------------------------------------------------------------------ setup */

static void find_uart(void)
{
	for (avr_io_t *io = g.avr->io_port; io; io = io->next)
		if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == '0')
			g.uart = (avr_uart_t *)io;
	if (!g.uart)
		die(EXIT_USAGE, "the %s has no UART0", g.mcu);
	for (avr_io_t *io = g.avr->io_port; io; io = io->next)
		if (io->kind && strcmp(io->kind, "extint") == 0)
			g.extint = (avr_extint_t *)io;
	g.extint_strict[0] = g.extint_strict[1] = 1; /* simavr's default */
	extint_tune();
	avr_irq_register_notify(g.uart->io.irq + UART_IRQ_OUTPUT, uart_out_hook, NULL);
	uart_setup_flags();
}

static void setup_vcd(void)
{
	if (!g.vcd_path)
		return;
	if (avr_vcd_init(g.avr, g.vcd_path, &g.vcd, 1000) != 0)
		die(EXIT_USAGE, "cannot open VCD file %s", g.vcd_path);
	avr_vcd_add_signal(&g.vcd, g.uart->io.irq + UART_IRQ_OUTPUT, 8, "uart0_tx");
	avr_vcd_add_signal(&g.vcd, g.uart->io.irq + UART_IRQ_INPUT, 8, "uart0_rx");
	const char ports[] = "BCD";
	for (int i = 0; ports[i]; i++) {
		avr_irq_t *irq = avr_io_getirq(g.avr, AVR_IOCTL_IOPORT_GETIRQ(ports[i]),
		                               IOPORT_IRQ_PIN_ALL);
		char name[8] = "portX";
		name[4] = ports[i];
		if (irq)
			avr_vcd_add_signal(&g.vcd, irq, 8, name);
	}
	avr_vcd_start(&g.vcd);
	g.vcd_on = 1;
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
	g.resets++;
	g.rx_release = 0;
	g.step_start = g.avr->cycle;
	if (g.verbose)
		msg("external reset (MCUSR.EXTRF set)");
}

/* The baud the firmware set on USART0 (ATmega328P: UCSR0A.U2X0, UBRR0H:L), the speed at
 * which simavr moves its bytes: the pty itself has none. */
static unsigned long uart0_baud(void)
{
	static const char *const at_0xc0[] = {"atmega48", "atmega88", "atmega168", "atmega328",
	                                      "atmega164", "atmega324", "atmega644", "atmega1284",
	                                      "atmega1280", "atmega1281", "atmega2560",
	                                      "atmega2561"};
	int known = 0;
	for (size_t i = 0; g.avr && i < sizeof(at_0xc0) / sizeof(at_0xc0[0]); i++)
		known |= strncmp(g.avr->mmcu, at_0xc0[i], strlen(at_0xc0[i])) == 0;
	if (!known)
		return 0; /* USART0 lives elsewhere on this part: not reported */
	unsigned ubrr = ((g.avr->data[0xC5] & 0x0f) << 8) | g.avr->data[0xC4];
	unsigned div = (g.avr->data[0xC0] & 0x02) ? 8 : 16;
	return (unsigned long)(g.avr->frequency / (div * (ubrr + 1ul)));
}

static void report(void)
{
	avr_cycle_count_t c = g.avr ? g.avr->cycle : 0;
	double emu = g.avr ? (double)c / g.avr->frequency : 0.0;
	double wall = (double)(now_ns() - g.wall0_ns) / 1e9;
	double awake = c > g.sleep_cycles ? (double)(c - g.sleep_cycles) : 0.0;
	char extra[160] = "", baud[32] = "";
	unsigned long bps = uart0_baud();
	if (bps)
		snprintf(baud, sizeof(baud), " at %lu baud", bps);
	if (g.mode == MODE_LOCKSTEP)
		snprintf(extra, sizeof(extra), ", stopped %.3f s waiting for input",
		         (double)g.frozen_ns / 1e9);
	else if (g.lag_events)
		snprintf(extra, sizeof(extra), ", fell behind real time %" PRIu64 " times",
		         g.lag_events);
	fprintf(stderr,
	        "hil-vmcu: ran %" PRIu64 " cycles (%.6f s emulated) in %.3f s: %.2fx real time, "
	        "%.1f M cycles/s, %.0f%% awake, %.1f M awake cycles/s, rx %" PRIu64
	        " tx %" PRIu64 " bytes%s [%s%s]\n",
	        (uint64_t)c, emu, wall, wall > 0 ? emu / wall : 0.0,
	        wall > 0 ? (double)c / wall / 1e6 : 0.0, c ? 100.0 * awake / (double)c : 0.0,
	        wall > 0 ? awake / wall / 1e6 : 0.0, g.rx_bytes, g.tx_bytes, baud,
	        g.mode == MODE_LOCKSTEP ? "lockstep" : "realtime", extra);
}

static void finish(int code, const char *fmt, ...) __attribute__((noreturn, format(printf, 2, 3)));
static void finish(int code, const char *fmt, ...)
{
	pump_io(); /* last bytes out */
	report();
	if (g.flash_out && g.avr && g.avr->flash)
		write_flash_hex(g.flash_out);
	if (g.vcd_on)
		avr_vcd_close(&g.vcd);
	cleanup_link();
	if (fmt) {
		char line[512];
		va_list ap;
		va_start(ap, fmt);
		vsnprintf(line, sizeof(line), fmt, ap);
		va_end(ap);
		fprintf(stderr, "hil-vmcu: %s%s\n", code ? "error: " : "", line);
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

static void usage(FILE *f)
{
	fputs("usage: hil-vmcu [options] [--elf] FIRMWARE.elf\n"
	      "       hil-vmcu [options] --bootloader BOOT.hex [--elf APP.elf]\n"
	      "  --elf FILE          firmware ELF to run\n"
	      "  --bootloader FILE   Intel HEX bootloader, run from its base address with\n"
	      "                      (without --elf) empty application flash\n"
	      "  --mcu NAME          MCU of the board (checked against the ELF; needed if the\n"
	      "                      ELF has no .mmcu section; default atmega328p with a bootloader)\n"
	      "  --freq HZ           clock of the board (same rules; default 16000000 with a bootloader)\n"
	      "  --link PATH         symlink to the pty's slave end\n"
	      "  --mode MODE         realtime or lockstep (default lockstep; realtime with a\n"
	      "                      bootloader, whose timeouts run on the MCU's clock)\n"
	      "  --step-ms MS        lockstep: emulated time from one burst of input to the next\n"
	      "                      (default 10; 0: input goes in as soon as it comes)\n"
	      "  --reset-on-open     external reset (MCUSR.EXTRF) whenever a client opens the\n"
	      "                      port, like a board's DTR auto-reset (default with a bootloader)\n"
	      "  --no-reset-on-open\n"
	      "  --vcd FILE          VCD trace: UART0 bytes and ports B, C, D\n"
	      "  --gdb PORT          GDB server on PORT (starts halted, waiting for gdb)\n"
	      "  --flash-out FILE    write the flash contents as Intel HEX on exit\n"
	      "  --cycles N          stop after N emulated cycles\n"
	      "  --exit-with-parent  stop when the process that started this one dies\n"
	      "  -v, --verbose       show simavr's messages and port events\n"
	      "SIGINT/SIGTERM/SIGHUP stop it (status 0); SIGUSR1 gives an external reset.\n",
	      f);
}

static void parse_args(int argc, char **argv)
{
	enum { O_ELF = 256, O_BOOT, O_MCU, O_FREQ, O_LINK, O_MODE, O_STEP, O_RESET,
	       O_NORESET, O_VCD, O_GDB, O_FLASHOUT, O_CYCLES, O_PARENT };
	static const struct option opts[] = {
		{"elf", required_argument, 0, O_ELF},
		{"bootloader", required_argument, 0, O_BOOT},
		{"mcu", required_argument, 0, O_MCU},
		{"freq", required_argument, 0, O_FREQ},
		{"link", required_argument, 0, O_LINK},
		{"mode", required_argument, 0, O_MODE},
		{"step-ms", required_argument, 0, O_STEP},
		{"reset-on-open", no_argument, 0, O_RESET},
		{"no-reset-on-open", no_argument, 0, O_NORESET},
		{"vcd", required_argument, 0, O_VCD},
		{"gdb", required_argument, 0, O_GDB},
		{"flash-out", required_argument, 0, O_FLASHOUT},
		{"cycles", required_argument, 0, O_CYCLES},
		{"exit-with-parent", no_argument, 0, O_PARENT},
		{"verbose", no_argument, 0, 'v'},
		{"help", no_argument, 0, 'h'},
		{0, 0, 0, 0},
	};
	int c;
	char *end;
	while ((c = getopt_long(argc, argv, "vh", opts, NULL)) != -1) {
		switch (c) {
		case O_ELF: g.elf = optarg; break;
		case O_BOOT: g.bootloader = optarg; break;
		case O_MCU: g.mcu = optarg; break;
		case O_FREQ: {
			unsigned long v = strtoul(optarg, &end, 10);
			if (*end || v == 0 || v > 100000000UL)
				die(EXIT_USAGE, "bad --freq '%s'", optarg);
			g.freq = (uint32_t)v;
			break;
		}
		case O_LINK: g.link = optarg; break;
		case O_MODE:
			if (strcmp(optarg, "realtime") == 0)
				g.mode = MODE_REALTIME;
			else if (strcmp(optarg, "lockstep") == 0)
				g.mode = MODE_LOCKSTEP;
			else
				die(EXIT_USAGE, "bad --mode '%s' (realtime or lockstep)", optarg);
			break;
		case O_STEP:
			g.step_ms = strtod(optarg, &end);
			if (*end || g.step_ms < 0 || g.step_ms > 60000)
				die(EXIT_USAGE, "bad --step-ms '%s'", optarg);
			break;
		case O_RESET: g.reset_on_open = 1; break;
		case O_NORESET: g.reset_on_open = 0; break;
		case O_VCD: g.vcd_path = optarg; break;
		case O_GDB: {
			long v = strtol(optarg, &end, 10);
			if (*end || v <= 0 || v > 65535)
				die(EXIT_USAGE, "bad --gdb port '%s'", optarg);
			g.gdb_port = (int)v;
			break;
		}
		case O_FLASHOUT: g.flash_out = optarg; break;
		case O_CYCLES:
			g.cycle_limit = strtoull(optarg, &end, 10);
			if (*end || !g.cycle_limit)
				die(EXIT_USAGE, "bad --cycles '%s'", optarg);
			break;
		case O_PARENT: {
			/* stop (as on SIGTERM) when the process that started us dies */
			pid_t parent = getppid();
			prctl(PR_SET_PDEATHSIG, SIGTERM);
			if (getppid() != parent)
				exit(0);
			break;
		}
		case 'v': g.verbose = 1; break;
		case 'h': usage(stdout); exit(0);
		default: usage(stderr); exit(EXIT_USAGE);
		}
	}
	if (optind < argc && !g.elf)
		g.elf = argv[optind++];
	if (optind < argc)
		die(EXIT_USAGE, "unexpected argument '%s'", argv[optind]);
	if (!g.elf && !g.bootloader)
		die(EXIT_USAGE, "give a firmware ELF (--elf) or a bootloader (--bootloader)");
	if (g.reset_on_open < 0)
		g.reset_on_open = g.bootloader != NULL;
	/* bootloaders poll with timeouts on the MCU's clock: lockstep would run them out early */
	if (g.mode < 0)
		g.mode = g.bootloader ? MODE_REALTIME : MODE_LOCKSTEP;
	if (g.bootloader && !g.elf) {
		if (!g.mcu)
			g.mcu = "atmega328p";
		if (!g.freq)
			g.freq = 16000000;
	}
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

	if (g.elf)
		load_elf();
	make_avr();
	if (g.elf) {
		check_elf_fits();
		avr_load_firmware(g.avr, &fw);
	}
	g.avr->frequency = g.freq;
	if (g.bootloader)
		load_bootloader();

	find_uart();
	g.io_period = avr_usec_to_cycles(g.avr, IO_PERIOD_US);
	g.step = (avr_cycle_count_t)(g.step_ms * 1e-3 * g.freq);
	g.io = (avr_io_t){.kind = "hil-vmcu", .reset = io_reset};
	avr_register_io(g.avr, &g.io);
	avr_cycle_timer_register(g.avr, g.io_period, io_timer, NULL);
	setup_vcd();
	if (g.bootloader && g.avr->reset_flags.extrf.reg)
		avr_regbit_set(g.avr, g.avr->reset_flags.extrf); /* as after a DTR pulse */

	if (pipe2(g.sigpipe, O_CLOEXEC | O_NONBLOCK) != 0)
		die(EXIT_RUNTIME, "pipe: %s", strerror(errno));
	struct sigaction sa;
	memset(&sa, 0, sizeof(sa));
	sa.sa_handler = on_signal;
	sigemptyset(&sa.sa_mask);
	sigaction(SIGINT, &sa, NULL);
	sigaction(SIGTERM, &sa, NULL);
	sigaction(SIGHUP, &sa, NULL);
	sigaction(SIGUSR1, &sa, NULL);
	sa.sa_handler = on_alarm;
	sigaction(SIGALRM, &sa, NULL);
	signal(SIGPIPE, SIG_IGN);

	open_pty();
	if (g.gdb_port) {
		g.avr->gdb_port = g.gdb_port;
		if (avr_gdb_init(g.avr) != 0)
			die(EXIT_USAGE, "cannot start the GDB server on port %d", g.gdb_port);
		g.avr->state = cpu_Stopped;
	}
	g.avr->sleep = sleep_cb; /* after avr_gdb_init, which installs its own */
	make_link();
	msg("%s at %" PRIu32 " Hz, %s, UART0 on %s%s%s%s", g.mcu, g.freq,
	    g.mode == MODE_LOCKSTEP ? "lockstep" : "realtime", g.slave, g.link ? " (link " : "",
	    g.link ? g.link : "", g.link ? ")" : "");
	if (g.gdb_port)
		msg("GDB server on port %d: the AVR is halted until gdb continues it", g.gdb_port);

	g.wall0_ns = now_ns();
	reanchor();
	const uint8_t *flash = g.avr->flash;
	for (;;) {
		if (g.stop_signal)
			finish(EXIT_STOPPED, "stopped by signal %d", (int)g.stop_signal);
		if (g.reset_pending) {
			g.reset_pending = 0;
			g.parked = 0;
			external_reset();
			if (g.mode == MODE_REALTIME)
				reanchor();
		}
		if (g.parked) {
			wait_io(20000000);
			pump_io();
			g.rxq.tail = g.rxq.head; /* nobody is listening */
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
					g.parked = 1;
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
		if (g.crash_pending && g.gdb_port) {
			g.crash_pending = 0;
			halt_for_gdb("%s", g.last_error);
			g.last_error[0] = 0;
			continue;
		}
		if (state == cpu_Crashed || g.crash_pending)
			finish(EXIT_CRASHED, "firmware crashed at PC 0x%04x after %" PRIu64 " cycles%s%s",
			       pc, (uint64_t)g.avr->cycle, g.last_error[0] ? ": " : "", g.last_error);
		if (state == cpu_Done)
			finish(EXIT_HALTED, "firmware stopped at PC 0x%04x after %" PRIu64 " cycles", pc,
			       (uint64_t)g.avr->cycle);
		if (g.cycle_limit && g.avr->cycle >= g.cycle_limit)
			finish(EXIT_STOPPED, "stopped after %" PRIu64 " cycles (--cycles)",
			       (uint64_t)g.avr->cycle);
	}
}
