/*
 * vmcu_pty.c: the bridge between the AVR's UART0 and a pseudo-terminal.
 *
 * Bytes from the pty wait in rxq until the UART's input FIFO has room; bytes from the UART
 * wait in txq until the pty takes them. Everything here runs on the simulation thread
 * (from the run loop, the cycle timers and the sleep callback), never blocking but in
 * wait_io(). The signal handlers only set a flag and write to a self-pipe that wait_io()
 * polls.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdio.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_uart.h"
#include "sim_avr.h"

#include "vmcu.h"
#include "vmcu_pace.h"
#include "vmcu_pty.h"

DEFINE_FIFO(uint16_t, uart_fifo);

#define QSIZE 65536u /* power of two */

typedef struct {
	uint8_t buf[QSIZE];
	uint32_t head, tail; /* free-running; count = head - tail */
} queue_t;

static uint32_t q_count(const queue_t *q)
{
	return q->head - q->tail;
}

static uint32_t q_room(const queue_t *q)
{
	return QSIZE - q_count(q);
}

static void q_put(queue_t *q, uint8_t b)
{
	if (q_room(q)) {
		q->buf[q->head % QSIZE] = b;
		q->head++;
	}
}

static int master = -1;
static char slave[128];
static int client; /* a client has the slave end open */
static queue_t rxq, txq;
static uint64_t tx_dropped;
static int sigpipe[2] = {-1, -1};

static void check_uart_rate(void);

uint32_t pty_rx_count(void)
{
	return q_count(&rxq);
}

uint32_t pty_tx_count(void)
{
	return q_count(&txq);
}

void pty_rx_discard(void)
{
	rxq.tail = rxq.head;
}

const char *pty_name(void)
{
	return slave;
}

/* ------------------------------------------------------------------ signals */

static void on_alarm(int sig)
{
	/* stuck in simavr's GDB server (it waits in accept() for gdb to come back) */
	static const char line[] = "hil-vmcu: stopped while the GDB server waited for gdb\n";
	(void)sig;
	cleanup_link();
	ssize_t r = write(STDERR_FILENO, line, sizeof(line) - 1);
	(void)r;
	_exit(EXIT_SIGNAL + g.stop_signal);
}

static void on_signal(int sig)
{
	char c = sig == SIGUSR1 ? 'r' : 's';
	if (sig != SIGUSR1) {
		g.stop_signal = sig;
		if (g.gdb_port)
			alarm(1);
	}
	ssize_t r = write(sigpipe[1], &c, 1);
	(void)r;
}

static void drain_sigpipe(void)
{
	char buf[64];
	ssize_t n;
	while ((n = read(sigpipe[0], buf, sizeof(buf))) > 0)
		for (ssize_t i = 0; i < n; i++)
			if (buf[i] == 'r')
				g.reset_pending = 1;
}

void setup_signals(void)
{
	if (pipe2(sigpipe, O_CLOEXEC | O_NONBLOCK) != 0)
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
}

/* ------------------------------------------------------------------ pty */

static void set_nonblock(int fd)
{
	int fl = fcntl(fd, F_GETFL);
	if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0)
		die(EXIT_RUNTIME, "fcntl: %s", strerror(errno));
}

void open_pty(void)
{
	int m, s;
	if (openpty(&m, &s, slave, NULL, NULL) < 0)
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
	master = m;
}

void make_link(void)
{
	if (!g.link)
		return;
	struct stat st;
	if (lstat(g.link, &st) == 0 && !S_ISLNK(st.st_mode))
		die(EXIT_USAGE, "--link %s exists and is not a symlink; not replacing it", g.link);
	char tmp[PATH_MAX];
	snprintf(tmp, sizeof(tmp), "%s.%ld.tmp", g.link, (long)getpid());
	unlink(tmp);
	if (symlink(slave, tmp) != 0 || rename(tmp, g.link) != 0) {
		int e = errno;
		const char *link = g.link;
		unlink(tmp);
		g.link = NULL; /* not ours: cleanup must not remove it */
		die(EXIT_USAGE, "--link %s: cannot create it: %s", link, strerror(e));
	}
}

void cleanup_link(void)
{
	if (!g.link || !slave[0])
		return;
	char target[sizeof(slave)];
	ssize_t n = readlink(g.link, target, sizeof(target) - 1);
	if (n > 0) {
		target[n] = 0;
		if (strcmp(target, slave) == 0)
			unlink(g.link);
	}
	g.link = NULL;
}

static void client_event(int open)
{
	if (open == client)
		return;
	client = open;
	if (g.verbose)
		msg("client %s the port", open ? "opened" : "closed");
	if (open && g.reset_on_open)
		g.reset_pending = 1; /* the DTR pulse of a real board's auto-reset */
	/* on close, what it has sent is still delivered; what it did not read is lost */
	if (!open)
		txq.tail = txq.head;
}

/* Move bytes between the pty and the UART, without blocking. */
void pump_io(void)
{
	/* pty -> queue; not while lockstep holds a burst back (the next one waits for it) */
	while (q_room(&rxq) >= 4096 && g.avr->cycle >= g.rx_release) {
		uint8_t buf[4096];
		ssize_t n = read(master, buf, sizeof(buf));
		if (n > 0) {
			client_event(1);
			if (g.mode == MODE_LOCKSTEP)
				lockstep_burst();
			for (ssize_t i = 0; i < n; i++)
				q_put(&rxq, buf[i]);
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
	if (g.uart && q_count(&rxq) && g.avr->cycle >= g.rx_release && !g.reset_pending &&
	    avr_regbit_get(g.avr, g.uart->rxen)) {
		avr_irq_t *in = g.uart->io.irq + UART_IRQ_INPUT;
		while (q_count(&rxq) && !uart_fifo_isfull(&g.uart->input)) {
			check_uart_rate();
			uint8_t b = rxq.buf[rxq.tail % QSIZE];
			rxq.tail++;
			avr_raise_irq(in, b);
			g.rx_bytes++;
			g.last_rx_cycle = g.avr->cycle;
		}
	}
	/* queue -> pty */
	while (q_count(&txq)) {
		if (!client) { /* nobody listening: the bytes go nowhere, as on a board */
			tx_dropped += q_count(&txq);
			txq.tail = txq.head;
			break;
		}
		uint32_t start = txq.tail % QSIZE;
		uint32_t len = q_count(&txq);
		if (len > QSIZE - start)
			len = QSIZE - start;
		ssize_t n = write(master, txq.buf + start, len);
		if (n > 0) {
			txq.tail += (uint32_t)n;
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
void wait_io(int64_t timeout_ns)
{
	struct pollfd fds[2];
	int n = 0;
	fds[n++] = (struct pollfd){.fd = sigpipe[0], .events = POLLIN};
	if (client) {
		short ev = 0;
		if (q_room(&rxq) >= 4096)
			ev |= POLLIN;
		if (q_count(&txq))
			ev |= POLLOUT;
		fds[n++] = (struct pollfd){.fd = master, .events = ev};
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

/* ------------------------------------------------------------------ UART0 */

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	check_uart_rate();
	g.tx_bytes++;
	if (!client) {
		tx_dropped++;
		return;
	}
	q_put(&txq, (uint8_t)value);
}

void uart_setup_flags(void)
{
	/* No console printing of UART bytes, and no usleep when firmware polls UCSRnA (the
	 * POLL_SLEEP flag makes polling firmware, bootloaders included, very slow). */
	uint32_t f = 0;
	avr_ioctl(g.avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
	f &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
	avr_ioctl(g.avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
}

int uart_tx_idle(void)
{
	if (!g.uart)
		return 1;
	/* UDRE is clear from the write of UDR until the byte has gone out */
	return avr_regbit_get(g.avr, g.uart->udrc.raised) != 0;
}

int uart_rx_idle(void)
{
	return !g.uart || uart_fifo_isempty(&g.uart->input);
}

void find_uart(void)
{
	for (avr_io_t *io = g.avr->io_port; io; io = io->next)
		if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == '0')
			g.uart = (avr_uart_t *)io;
	if (!g.uart)
		die(EXIT_USAGE, "the %s has no UART0", g.mcu);
	find_extint();
	avr_irq_register_notify(g.uart->io.irq + UART_IRQ_OUTPUT, uart_out_hook, NULL);
	uart_setup_flags();
}

/* USART0's rate registers (ATmega328P and its kin: UCSR0A.U2X0, UBRR0H:L); 0 if USART0
 * lives elsewhere on this MCU. */
static int uart0_setting(unsigned *ubrr, unsigned *u2x)
{
	static const char *const at_0xc0[] = {"atmega48",   "atmega88",   "atmega168",  "atmega328",
	                                      "atmega164",  "atmega324",  "atmega644",  "atmega1284",
	                                      "atmega1280", "atmega1281", "atmega2560", "atmega2561"};
	int known = 0;
	for (size_t i = 0; g.avr && i < sizeof(at_0xc0) / sizeof(at_0xc0[0]); i++)
		known |= strncmp(g.avr->mmcu, at_0xc0[i], strlen(at_0xc0[i])) == 0;
	if (!known)
		return 0;
	*ubrr = ((g.avr->data[0xC5] & 0x0f) << 8) | g.avr->data[0xC4];
	*u2x = (g.avr->data[0xC0] & 0x02) != 0;
	return 1;
}

static unsigned long rate_of(unsigned ubrr, unsigned u2x)
{
	return (unsigned long)(g.avr->frequency / ((u2x ? 8ul : 16ul) * (ubrr + 1ul)));
}

/* The baud the firmware set on USART0, the speed at which simavr moves its bytes (the pty
 * itself has none); 0 if unknown for this MCU. */
unsigned long uart0_baud(void)
{
	unsigned ubrr, u2x;
	return uart0_setting(&ubrr, &u2x) ? rate_of(ubrr, u2x) : 0;
}

/* --baud: the rate the host's end of the link runs at. The emulated UART moves bytes
 * whatever the two ends' rates, so a firmware built for another rate would run with no
 * word and wrong timing: refuse it when the rate it set for the byte that now moves
 * differs from --baud by more than the UART's tolerance. Called for every byte; only a
 * new setting is looked at (a bootloader's rate, then the application's). */
static void check_uart_rate(void)
{
	static unsigned seen_ubrr = ~0u, seen_u2x = ~0u;
	unsigned ubrr, u2x;
	if (!g.baud || !uart0_setting(&ubrr, &u2x) || (ubrr == seen_ubrr && u2x == seen_u2x))
		return;
	seen_ubrr = ubrr;
	seen_u2x = u2x;
	unsigned long fw = rate_of(ubrr, u2x);
	double off = ((double)fw - (double)g.baud) / (double)g.baud;
	if (off < 0)
		off = -off;
	if (100.0 * off > g.baud_tolerance)
		die(EXIT_USAGE,
		    "firmware's UART runs at %lu baud (UBRR0=%u, U2X0=%u), the bench at %lu: rebuild it "
		    "for %lu or give --baud %lu",
		    fw, ubrr, u2x, g.baud, g.baud, fw);
}
