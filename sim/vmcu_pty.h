/*
 * vmcu_pty.h: the bridge between the AVR's UART0 and a pseudo-terminal (vmcu_pty.c), a part
 * with its own struct as simavr's uart_pty_t: pty_open(), then pty_connect() to the AVR.
 */
#ifndef VMCU_PTY_H
#define VMCU_PTY_H

#include <stdint.h>

#include "avr_uart.h"
#include "sim_avr.h"

#include "vmcu.h"

#define PTY_QSIZE 65536u /* power of two */

enum pty_event { PTY_INPUT, PTY_OUTPUT };

struct vmcu_pty_queue {
	uint8_t buf[PTY_QSIZE];
	uint32_t head, tail; /* free-running; count = head - tail */
};

struct vmcu_pty {
	avr_t *avr;
	avr_uart_t *uart;
	const struct vmcu_opts *opts;
	int master;
	char slave[128];
	const char *link; /* ours to remove at exit; NULL once removed, or if not ours */
	int client;       /* a client has the slave end open */
	struct vmcu_pty_queue rxq, txq;
	uint32_t tx_release; /* txq's bytes before this one may be written (a frame, or a pause) */
	int tx_torn;         /* the start of the frame in progress went nowhere: drop its rest */
	unsigned seen_ubrr, seen_u2x; /* the UART rate check_uart_rate() saw last */

	/* the one callback to the pacer: bytes just came from the host, or output is about to
	 * be written to the pty (the pacer may hold emulated time until it is due) */
	void (*on_event)(void *ctx, enum pty_event event);
	void *ctx;

	/* read by the others */
	int reset_request;               /* a signal or a client opening the port asked for one */
	avr_cycle_count_t rx_release;    /* no input into the UART before this cycle (lockstep) */
	avr_cycle_count_t last_rx_cycle; /* when the last byte went into the UART */
	avr_cycle_count_t last_tx_cycle; /* when the UART last took a byte from the AVR */
	uint64_t rx_bytes, tx_bytes, tx_dropped;
};

/* a raw pty, its master end non-blocking, its slave end closed until a client opens it */
struct vmcu_pty *pty_open(const struct vmcu_opts *o);
/* UART0 of avr (exit 2 if the MCU has none) hooked to the queues */
void pty_connect(struct vmcu_pty *p, avr_t *avr);
/* the pty's slave end */
const char *pty_name(const struct vmcu_pty *p);
/* --link: a symlink to the slave end, put in place atomically; pty_remove_link(p) removes
 * it (a void * for log_on_exit) */
void pty_make_link(struct vmcu_pty *p);
void pty_remove_link(void *p);

/* move bytes between the pty and the UART, without blocking */
void pty_pump(struct vmcu_pty *p);
/* wait up to timeout_ns (<0: forever) for pty input, room for output, or a signal */
void pty_wait(struct vmcu_pty *p, int64_t timeout_ns);

/* bytes from the host not yet given to the UART; bytes for the host released (a frame's
 * end, a pause) but not yet written */
uint32_t pty_rx_count(const struct vmcu_pty *p);
uint32_t pty_tx_count(const struct vmcu_pty *p);
/* forget the bytes from the host not yet given to the UART */
void pty_rx_discard(struct vmcu_pty *p);

/* simavr's UART flags as the bridge needs them */
void pty_uart_flags(struct vmcu_pty *p);
/* after an external reset: the unwritten output dropped, the UART's flags set again */
void pty_reset(struct vmcu_pty *p);
/* nothing being sent; nothing received but not read by the firmware */
int pty_uart_tx_idle(const struct vmcu_pty *p);
int pty_uart_rx_idle(const struct vmcu_pty *p);
/* the baud the firmware set on USART0, 0 if unknown for this MCU */
unsigned long pty_uart_baud(const struct vmcu_pty *p);

#endif /* VMCU_PTY_H */
