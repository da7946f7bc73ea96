/*
 * uart.c - USART0 driver. RX: an interrupt fills a ring the main loop drains, and within a
 * frame the main loop may read the USART itself (uart_rx_wait). TX: polled, each byte written
 * as soon as the USART can take it. The baud rate comes from BAUD (target_gen.h) at build
 * time (util/setbaud.h picks U2X): 16 MHz divides 250k, 500k, 1M and 2M exactly; 115,200 is
 * 2.1 % off.
 *
 * Why TX is polled: a TX ring drained by the data-register-empty interrupt costs the
 * interrupt's entry and exit (~60 cycles) a byte, near the 80 cycles a byte lasts at 2 Mbaud,
 * and leaves the line idle for the interrupt's latency whenever the USART holds no second
 * byte (so in the virtual MCU, which models no TX double buffer). The sender has nothing else
 * to do meanwhile: it waits for its answer to go out, and received bytes still go into the
 * RX ring.
 */
#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#define BAUD_TOL 3
#include <util/setbaud.h>

#define RX_SIZE 128u /* power of two: a SENSOR frame is 25 bytes, a step ~3 ms */

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_wake_armed;
volatile uint16_t uart_rx_overruns;

void uart_init(void)
{
	UBRR0H = UBRRH_VALUE;
	UBRR0L = UBRRL_VALUE;
#if USE_2X
	UCSR0A = (uint8_t)(1u << U2X0);
#else
	UCSR0A = 0;
#endif
	UCSR0C = (uint8_t)((1u << UCSZ01) | (1u << UCSZ00)); /* 8N1 */
	UCSR0B = (uint8_t)((1u << RXEN0) | (1u << TXEN0) | (1u << RXCIE0));
}

/* Into the ring, or counted lost if it is full. Inline: the interrupt calls no function
 * (a call would make it save every call-clobbered register). */
static inline __attribute__((always_inline)) void rx_store(uint8_t b)
{
	const uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
	if (next == rx_tail) {
		uart_rx_overruns++;
		return;
	}
	rx_buf[rx_head] = b;
	rx_head = next;
}

ISR(USART_RX_vect)
{
	rx_store(UDR0);
	if (rx_wake_armed) { /* the byte that ends a sleep: the main loop polls the rest */
		UCSR0B &= (uint8_t) ~(1u << RXCIE0);
		rx_wake_armed = 0;
	}
}

uint8_t uart_rx_pending(void)
{
	return rx_head != rx_tail;
}

uint8_t uart_getc(uint8_t *b)
{
	if (rx_head == rx_tail)
		return 0;
	*b = rx_buf[rx_tail];
	rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
	return 1;
}

void uart_rx_poll_begin(void)
{
	UCSR0B &= (uint8_t) ~(1u << RXCIE0); /* no interrupt writes UCSR0B: no race */
}

void uart_rx_wake_arm(uint8_t on)
{
	rx_wake_armed = on;
}

void uart_rx_poll_end(void)
{
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		UCSR0B |= (uint8_t)(1u << RXCIE0);
		/* A byte that came meanwhile: the interrupt would take it once enabled (simavr
		 * raises it only when a byte comes, so it would wait for the next). */
		if (UCSR0A & (1u << RXC0))
			rx_store(UDR0);
	}
}

void uart_write(const uint8_t *data, uint8_t n)
{
	uint8_t i;
	for (i = 0; i < n; i++)
		uart_putc(data[i]);
}
