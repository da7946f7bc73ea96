/* uart.h - USART0: RX interrupt into a ring buffer, or polled within a frame; TX polled. */
#ifndef HIL_UART_H
#define HIL_UART_H

#include "target_gen.h" /* F_CPU and BAUD of this build */

#include <avr/io.h>
#include <stdint.h>

void uart_init(void);
/* Next received byte into *b; 0 when the ring is empty. */
uint8_t uart_getc(uint8_t *b);
uint8_t uart_rx_pending(void);

/* Polled receive, for the rest of a frame that has begun: at 2 Mbaud a byte comes every 80
 * cycles, less than the RX interrupt and a pass of the main loop take around one. Between
 * begin (RX interrupt off) and end (on again, a byte waiting in the USART into the ring)
 * the caller reads what the ring holds (uart_getc) and then the USART (uart_rx_wait). */
void uart_rx_poll_begin(void);
void uart_rx_poll_end(void);
/* Armed (with interrupts off, just before sleeping), the RX interrupt turns itself off after
 * the byte that wakes the CPU: else it would take every next byte too, each time before the
 * main loop, which has woken to poll them, gets to turn it off. Disarm after the sleep; the
 * main loop's polled receive turns the interrupt back on. */
void uart_rx_wake_arm(uint8_t on);

/* uart_rx_wait's limit, in turns of its loop (~7 cycles each): two byte times of 10 bits. */
#define UART_RX_WAIT_SPINS ((uint16_t)(2ul * 10ul * F_CPU / BAUD / 7ul + 1ul))

/* The next byte straight from the USART (inline: this is the per-byte path); 0 if none came
 * within about two byte times. */
static inline uint8_t uart_rx_wait(uint8_t *b)
{
	uint16_t spins = UART_RX_WAIT_SPINS;
	while (!(UCSR0A & (1u << RXC0))) {
		if (--spins == 0)
			return 0;
	}
	*b = UDR0;
	return 1;
}

/* Send one byte: waits (busy) until the USART can take it. */
static inline void uart_putc(uint8_t b)
{
	while (!(UCSR0A & (1u << UDRE0))) {
	}
	UDR0 = b;
}

/* Send n bytes, the same way. */
void uart_write(const uint8_t *data, uint8_t n);
/* Bytes lost because the RX ring was full (wraps). */
extern volatile uint16_t uart_rx_overruns;

#endif
