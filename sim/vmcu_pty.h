/*
 * vmcu_pty.h: the bridge between the AVR's UART0 and a pseudo-terminal (vmcu_pty.c).
 */
#ifndef VMCU_PTY_H
#define VMCU_PTY_H

#include <stdint.h>

/* the self-pipe and the handlers: SIGINT/SIGTERM/SIGHUP stop, SIGUSR1 resets */
void setup_signals(void);

/* a raw pty, its master end non-blocking, its slave end closed until a client opens it */
void open_pty(void);
/* the pty's slave end, "" before open_pty() */
const char *pty_name(void);
/* --link: a symlink to the slave end, put in place atomically; removed by cleanup_link() */
void make_link(void);
void cleanup_link(void);

/* move bytes between the pty and the UART, without blocking */
void pump_io(void);
/* wait up to timeout_ns (<0: forever) for pty input, room for output, or a signal */
void wait_io(int64_t timeout_ns);

/* bytes from the host not yet given to the UART, bytes for the host not yet written */
uint32_t pty_rx_count(void);
uint32_t pty_tx_count(void);
/* forget the bytes from the host not yet given to the UART */
void pty_rx_discard(void);

/* UART0: find it (exit 2 if the MCU has none) and hook it to the queues */
void find_uart(void);
/* simavr's UART flags as the bridge needs them; again after each reset */
void uart_setup_flags(void);
/* nothing being sent, nothing received but not read by the firmware */
int uart_tx_idle(void);
int uart_rx_idle(void);
/* the baud the firmware set on USART0, 0 if unknown for this MCU */
unsigned long uart0_baud(void);

#endif /* VMCU_PTY_H */
