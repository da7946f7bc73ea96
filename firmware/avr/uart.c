/*
 * uart.c - USART0 driver: RX ISR fills a ring the main loop drains; TX ring drained by the
 * data-register-empty ISR. The baud rate comes from BAUD (target_gen.h) at build time
 * (util/setbaud.h picks U2X): 16 MHz divides 250k, 500k and 1M exactly; 115,200 is 2.1 % off.
 */
#include "uart.h"

#include "target_gen.h" /* F_CPU and BAUD of this build */

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <util/atomic.h>

#define BAUD_TOL 3
#include <util/setbaud.h>

#define RX_SIZE 128u /* power of two: a SENSOR frame is 25 bytes, a step ~3 ms */
#define TX_SIZE 64u  /* an ACTUATE frame is 28 bytes, HELLO 19, STATUS 27 */

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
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

ISR(USART_RX_vect)
{
	const uint8_t b = UDR0;
	const uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
	if (next == rx_tail) {
		uart_rx_overruns++;
		return;
	}
	rx_buf[rx_head] = b;
	rx_head = next;
}

ISR(USART_UDRE_vect)
{
	if (tx_head == tx_tail) {
		UCSR0B &= (uint8_t) ~(1u << UDRIE0);
		return;
	}
	UDR0 = tx_buf[tx_tail];
	tx_tail = (uint8_t)((tx_tail + 1u) & (TX_SIZE - 1u));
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

void uart_write(const uint8_t *data, uint8_t n)
{
	uint8_t i;
	for (i = 0; i < n; i++) {
		const uint8_t next = (uint8_t)((tx_head + 1u) & (TX_SIZE - 1u));
		while (next == tx_tail) {
			/* Ring full: idle until the UDRE interrupt has sent a byte. */
			set_sleep_mode(SLEEP_MODE_IDLE);
			cli();
			if (next == tx_tail) {
				sleep_enable();
				sei();
				sleep_cpu();
				sleep_disable();
			}
			sei();
		}
		tx_buf[tx_head] = data[i];
		tx_head = next;
		UCSR0B |= (uint8_t)(1u << UDRIE0);
	}
}
