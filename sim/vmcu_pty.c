/*
 * vmcu_pty.c: the bridge between the AVR's UART0 and a pseudo-terminal.
 *
 * Bytes from the pty wait in p->rxq until the UART's input FIFO has room; bytes from the UART
 * wait in p->txq until the pty takes them. Everything here runs on the simulation thread
 * (from the run loop, the cycle timers and the sleep callback), never blocking but in
 * pty_wait(), which also wakes on a signal (vmcu_sig.c's self-pipe). Its state is its own
 * struct vmcu_pty, like simavr's uart_pty_t: made by pty_open(), hooked to the AVR's UART0
 * by pty_connect().
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <stdlib.h>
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
#include "vmcu_log.h"
#include "vmcu_pty.h"
#include "vmcu_sig.h"

DEFINE_FIFO(uint16_t, uart_fifo);

#define TX_FLUSH_BYTES 256 /* written at once when this many wait, delimiter or not */

static uint32_t q_count(const struct vmcu_pty_queue *q)
{
	return q->head - q->tail;
}

static uint32_t q_room(const struct vmcu_pty_queue *q)
{
	return PTY_QSIZE - q_count(q);
}

static void q_put(struct vmcu_pty_queue *q, uint8_t b)
{
	if (q_room(q)) {
		q->buf[q->head % PTY_QSIZE] = b;
		q->head++;
	}
}

static void check_uart_rate(struct vmcu_pty *p);
static void write_out(struct vmcu_pty *p);

uint32_t pty_rx_count(const struct vmcu_pty *p)
{
	return q_count(&p->rxq);
}

uint32_t pty_tx_count(const struct vmcu_pty *p)
{
	return p->tx_release - p->txq.tail;
}

void pty_rx_discard(struct vmcu_pty *p)
{
	p->rxq.tail = p->rxq.head;
}

const char *pty_name(const struct vmcu_pty *p)
{
	return p->slave;
}

/* ------------------------------------------------------------------ pty */

static void set_nonblock(int fd)
{
	int fl = fcntl(fd, F_GETFL);
	if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0)
		die(EXIT_RUNTIME, "fcntl: %s", strerror(errno));
}

struct vmcu_pty *pty_open(const struct vmcu_opts *o)
{
	struct vmcu_pty *p = calloc(1, sizeof(*p));
	if (!p)
		die(EXIT_RUNTIME, "out of memory");
	p->opts = o;
	p->seen_ubrr = p->seen_u2x = ~0u;
	int m, s;
	if (openpty(&m, &s, p->slave, NULL, NULL) < 0)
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
	p->master = m;
	return p;
}

void pty_make_link(struct vmcu_pty *p)
{
	if (!p->opts->link)
		return;
	p->link = p->opts->link;
	struct stat st;
	if (lstat(p->link, &st) == 0 && !S_ISLNK(st.st_mode))
		die(EXIT_USAGE, "--link %s exists and is not a symlink; not replacing it", p->link);
	char tmp[PATH_MAX];
	snprintf(tmp, sizeof(tmp), "%s.%ld.tmp", p->link, (long)getpid());
	unlink(tmp);
	if (symlink(p->slave, tmp) != 0 || rename(tmp, p->link) != 0) {
		int e = errno;
		const char *link = p->link;
		unlink(tmp);
		p->link = NULL; /* not ours: cleanup must not remove it */
		die(EXIT_USAGE, "--link %s: cannot create it: %s", link, strerror(e));
	}
}

void pty_remove_link(void *pty)
{
	struct vmcu_pty *p = pty;
	if (!p || !p->link || !p->slave[0])
		return;
	char target[sizeof(p->slave)];
	ssize_t n = readlink(p->link, target, sizeof(target) - 1);
	if (n > 0) {
		target[n] = 0;
		if (strcmp(target, p->slave) == 0)
			unlink(p->link);
	}
	p->link = NULL;
}

static void client_event(struct vmcu_pty *p, int open)
{
	if (open == p->client)
		return;
	p->client = open;
	if (log_verbose())
		msg("client %s the port", open ? "opened" : "closed");
	if (open && p->opts->reset_on_open)
		p->reset_request = 1; /* the DTR pulse of a real board's auto-reset */
	/* on close, what it has sent is still delivered; what it did not read is lost */
	if (!open)
		p->txq.tail = p->tx_release = p->txq.head;
}

/* Move bytes between the pty and the UART, without blocking. */
void pty_pump(struct vmcu_pty *p)
{
	/* pty -> queue; not while lockstep holds a burst back (the next one waits for it) */
	while (q_room(&p->rxq) >= 4096 && p->avr->cycle >= p->rx_release) {
		uint8_t buf[4096];
		ssize_t n = read(p->master, buf, sizeof(buf));
		if (n > 0) {
			client_event(p, 1);
			if (p->on_event)
				p->on_event(p->ctx, PTY_INPUT);
			for (ssize_t i = 0; i < n; i++)
				q_put(&p->rxq, buf[i]);
			continue;
		}
		if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK))
			client_event(p, 1);
		else if (n < 0 && errno == EIO)
			client_event(p, 0);
		else if (n < 0 && errno != EINTR)
			die(EXIT_RUNTIME, "pty read: %s", strerror(errno));
		break;
	}
	/* queue -> UART: only as much as its input FIFO takes (no loss, no overrun), and only
	 * once the receiver is on (after a reset, bytes wait for the firmware to start) */
	if (p->uart && q_count(&p->rxq) && p->avr->cycle >= p->rx_release && !p->reset_request &&
	    avr_regbit_get(p->avr, p->uart->rxen)) {
		avr_irq_t *in = p->uart->io.irq + UART_IRQ_INPUT;
		while (q_count(&p->rxq) && !uart_fifo_isfull(&p->uart->input)) {
			check_uart_rate(p);
			uint8_t b = p->rxq.buf[p->rxq.tail % PTY_QSIZE];
			p->rxq.tail++;
			avr_raise_irq(in, b);
			p->rx_bytes++;
			p->last_rx_cycle = p->avr->cycle;
		}
	}
	write_out(p);
}

/* queue -> pty: what send() released, as much as the pty takes */
static void write_out(struct vmcu_pty *p)
{
	while (p->tx_release != p->txq.tail) {
		if (!p->client) { /* nobody listening: the bytes go nowhere, as on a board */
			p->tx_dropped += q_count(&p->txq);
			p->tx_torn = p->txq.buf[(p->txq.head - 1) % PTY_QSIZE] != 0x00;
			p->txq.tail = p->tx_release = p->txq.head;
			break;
		}
		uint32_t start = p->txq.tail % PTY_QSIZE;
		uint32_t len = p->tx_release - p->txq.tail;
		if (len > PTY_QSIZE - start)
			len = PTY_QSIZE - start;
		ssize_t n = write(p->master, p->txq.buf + start, len);
		if (n > 0) {
			p->txq.tail += (uint32_t)n;
			continue;
		}
		if (n < 0 && errno == EIO)
			client_event(p, 0);
		else if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
			die(EXIT_RUNTIME, "pty write: %s", strerror(errno));
		break;
	}
}

/* Wait up to timeout_ns (<0: forever) for pty input, room for output, or a signal. */
void pty_wait(struct vmcu_pty *p, int64_t timeout_ns)
{
	struct pollfd fds[2];
	int n = 0;
	fds[n++] = (struct pollfd){.fd = sig_fd(), .events = POLLIN};
	if (p->client) {
		short ev = 0;
		if (q_room(&p->rxq) >= 4096)
			ev |= POLLIN;
		if (pty_tx_count(p))
			ev |= POLLOUT;
		fds[n++] = (struct pollfd){.fd = p->master, .events = ev};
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
	if (r > 0 && (fds[0].revents & POLLIN) && sig_drain())
		p->reset_request = 1;
}

/* ------------------------------------------------------------------ UART0 */

/* the UART's time for one byte, in cycles */
static avr_cycle_count_t byte_cycles(const struct vmcu_pty *p)
{
	return p->uart->cycles_per_byte ? p->uart->cycles_per_byte : 160;
}

/* the AVR's output so far to the host, once the pacer says it is due */
static void send(struct vmcu_pty *p)
{
	if (p->on_event)
		p->on_event(p->ctx, PTY_OUTPUT);
	p->tx_release = p->txq.head;
	write_out(p);
}

static avr_cycle_count_t quiet_cycles(const struct vmcu_pty *p)
{
	return 2 * byte_cycles(p);
}

static avr_cycle_count_t flush_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
	struct vmcu_pty *p = param;
	(void)when;
	avr_cycle_count_t quiet = p->last_tx_cycle + quiet_cycles(p);
	if (avr->cycle < quiet)
		return quiet;
	send(p);
	return 0;
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	struct vmcu_pty *p = param;
	(void)irq;
	check_uart_rate(p);
	p->tx_bytes++;
	/* A client that opens the port while a frame goes out would see only its tail: one bad
	 * frame that no fault caused. Its rest is dropped too, up to its delimiter or a pause
	 * (other output), so that the host sees whole frames from its first byte on. */
	if (p->tx_torn && p->avr->cycle > p->last_tx_cycle + quiet_cycles(p))
		p->tx_torn = 0;
	p->last_tx_cycle = p->avr->cycle;
	if (!p->client || p->tx_torn) {
		p->tx_dropped++;
		p->tx_torn = value != 0x00;
		return;
	}
	q_put(&p->txq, (uint8_t)value);
	/* the host sees a frame when its 0x00 delimiter is written (firmware/core/hil_proto.h):
	 * one write() a frame; other output (a bootloader's, a test's echo) once the UART has
	 * been quiet for two bytes' time (a byte written on time follows its predecessor one
	 * byte's time later: a stream goes out in one write) */
	if (value == 0x00 || p->txq.head - p->tx_release >= TX_FLUSH_BYTES)
		send(p);
	else if (!avr_cycle_timer_status(p->avr, flush_timer, p))
		avr_cycle_timer_register(p->avr, quiet_cycles(p), flush_timer, p);
}

void pty_reset(struct vmcu_pty *p)
{
	/* the frame a reset cut short, not yet written: the host would only see it as garbage
	 * in front of the firmware's first frame after the reset */
	p->tx_dropped += q_count(&p->txq);
	p->txq.tail = p->tx_release = p->txq.head;
	p->tx_torn = 0;
	pty_uart_flags(p);
}

void pty_uart_flags(struct vmcu_pty *p)
{
	/* No console printing of UART bytes, and no usleep when firmware polls UCSRnA (the
	 * POLL_SLEEP flag makes polling firmware, bootloaders included, very slow). */
	uint32_t f = 0;
	avr_ioctl(p->avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
	f &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
	avr_ioctl(p->avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
}

int pty_uart_tx_idle(const struct vmcu_pty *p)
{
	if (!p->uart)
		return 1;
	/* UDRE is clear from the write of UDR until the byte has gone out */
	return avr_regbit_get(p->avr, p->uart->udrc.raised) != 0;
}

int pty_uart_rx_idle(const struct vmcu_pty *p)
{
	return !p->uart || uart_fifo_isempty(&p->uart->input);
}

void pty_connect(struct vmcu_pty *p, avr_t *avr)
{
	p->avr = avr;
	for (avr_io_t *io = avr->io_port; io; io = io->next)
		if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == '0')
			p->uart = (avr_uart_t *)io;
	if (!p->uart)
		die(EXIT_USAGE, "the %s has no UART0", avr->mmcu);
	avr_irq_register_notify(p->uart->io.irq + UART_IRQ_OUTPUT, uart_out_hook, p);
	pty_uart_flags(p);
}

/* USART0's rate registers (ATmega328P and its kin: UCSR0A.U2X0, UBRR0H:L); 0 if USART0
 * lives elsewhere on this MCU. */
static int uart0_setting(const avr_t *avr, unsigned *ubrr, unsigned *u2x)
{
	static const char *const at_0xc0[] = {"atmega48",   "atmega88",   "atmega168",  "atmega328",
	                                      "atmega164",  "atmega324",  "atmega644",  "atmega1284",
	                                      "atmega1280", "atmega1281", "atmega2560", "atmega2561"};
	int known = 0;
	for (size_t i = 0; i < sizeof(at_0xc0) / sizeof(at_0xc0[0]); i++)
		known |= strncmp(avr->mmcu, at_0xc0[i], strlen(at_0xc0[i])) == 0;
	if (!known)
		return 0;
	*ubrr = ((avr->data[0xC5] & 0x0f) << 8) | avr->data[0xC4];
	*u2x = (avr->data[0xC0] & 0x02) != 0;
	return 1;
}

static unsigned long rate_of(const avr_t *avr, unsigned ubrr, unsigned u2x)
{
	return (unsigned long)(avr->frequency / ((u2x ? 8ul : 16ul) * (ubrr + 1ul)));
}

/* The baud the firmware set on USART0, the speed at which simavr moves its bytes (the pty
 * itself has none); 0 if unknown for this MCU. */
unsigned long pty_uart_baud(const struct vmcu_pty *p)
{
	unsigned ubrr, u2x;
	return p->avr && uart0_setting(p->avr, &ubrr, &u2x) ? rate_of(p->avr, ubrr, u2x) : 0;
}

/* The byte time simavr 1.6 gives USART0 is wrong in two ways: it counts a parity bit that is
 * not enabled (11 bits for 8N1: 10 % slow), and it computes the time only when UBRR0L is
 * written, with U2X0 as it is then, so a firmware that sets U2X0 after UBRR (ours did, and
 * avr-libc's setbaud.h example does) runs at half its rate. Set it from the registers as
 * the hardware does: (UBRR0 + 1) x 16 (8 with U2X0) cycles a bit, and start, data, parity
 * if enabled, and stop bits. Called for every byte; cheap unless a register changed. */
static void fix_uart_timing(struct vmcu_pty *p)
{
	unsigned ubrr, u2x;
	if (!p->uart || !uart0_setting(p->avr, &ubrr, &u2x))
		return;
	const uint8_t b = p->avr->data[0xC1], c = p->avr->data[0xC2];
	const unsigned ucsz = ((b >> 2) & 1u) << 2 | ((c >> 1) & 3u);
	static const uint8_t data_bits[8] = {5, 6, 7, 8, 8, 8, 8, 9};
	const unsigned bits = 1u + data_bits[ucsz] + ((c & 0x20) ? 1u : 0u) + ((c & 0x08) ? 2u : 1u);
	const avr_cycle_count_t cycles = (avr_cycle_count_t)(ubrr + 1u) * (u2x ? 8u : 16u) * bits;
	if (p->uart->cycles_per_byte != cycles)
		p->uart->cycles_per_byte = cycles;
}

/* --baud: the rate the host's end of the link runs at. The emulated UART moves bytes
 * whatever the two ends' rates, so a firmware built for another rate would run with no
 * word and wrong timing: refuse it when the rate it set for the byte that now moves
 * differs from --baud by more than the UART's tolerance. Called for every byte; only a
 * new setting is looked at (a bootloader's rate, then the application's). */
static void check_uart_rate(struct vmcu_pty *p)
{
	unsigned long baud = p->opts->baud;
	unsigned ubrr, u2x;
	fix_uart_timing(p);
	if (!baud || !uart0_setting(p->avr, &ubrr, &u2x) ||
	    (ubrr == p->seen_ubrr && u2x == p->seen_u2x))
		return;
	p->seen_ubrr = ubrr;
	p->seen_u2x = u2x;
	unsigned long fw = rate_of(p->avr, ubrr, u2x);
	double off = ((double)fw - (double)baud) / (double)baud;
	if (off < 0)
		off = -off;
	if (100.0 * off > p->opts->baud_tolerance)
		die(EXIT_USAGE,
		    "firmware's UART runs at %lu baud (UBRR0=%u, U2X0=%u), the bench at %lu: rebuild it "
		    "for %lu or give --baud %lu",
		    fw, ubrr, u2x, baud, baud, fw);
}
