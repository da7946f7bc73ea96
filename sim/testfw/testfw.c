/*
 * Test firmware for the virtual MCU (hil-vmcu) tests, ATmega328P at 16 MHz.
 *
 * Not the bench firmware: a tiny program that exercises what the virtual MCU must get
 * right. One source, variants chosen at build time:
 *
 *   (default)  UART echo: RX interrupt into a ring buffer, UDRE interrupt out of another,
 *              sleep (idle mode) whenever there is nothing to do.
 *   -DTICKS    the echo, plus Timer2 ticking at 1 kHz and three command bytes:
 *                'T' -> 'T' and the tick count (uint32, little-endian)
 *                'B' -> 'B', then busy: the main loop no longer sleeps (spins on work)
 *                'I' -> 'I', then idle again: sleep between interrupts
 *                'M' -> stage marks in GPIOR0 for --profile (marks() says which), then 'M'
 *              every other byte is echoed.
 *   -DCRASH    sends "X" and then jumps into erased flash (what a smashed stack or a bad
 *              function pointer does on a real board).
 *   -DHALT     sends "H" and then sleeps with interrupts disabled (a dead MCU).
 *   -DSTREAM   sends the frame STREAM_FRAME back to back, for ever, from reset on (a host
 *              that opens the port meets it mid-frame).
 *   -DNOTHING  an empty loop, for building ELFs for the wrong MCU.
 *
 * BAUD defaults to 250000 (16 MHz / 16 / 250k is exact).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>

#ifndef BAUD
#define BAUD 250000UL
#endif

#ifdef WITH_MMCU
#include "avr/avr_mcu_section.h"
AVR_MCU(F_CPU, MMCU_NAME);
#endif

#ifdef NOTHING
int main(void)
{
	for (;;) {
	}
}
#else

#define RING 64u /* power of two */

static volatile uint8_t rx_buf[RING], tx_buf[RING];
static volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;

ISR(USART_RX_vect)
{
	uint8_t c = UDR0;
	uint8_t next = (uint8_t)((rx_head + 1u) & (RING - 1u));
	if (next != rx_tail) {
		rx_buf[rx_head] = c;
		rx_head = next;
	}
}

ISR(USART_UDRE_vect)
{
	if (tx_head == tx_tail) {
		UCSR0B &= (uint8_t)~_BV(UDRIE0);
		return;
	}
	UDR0 = tx_buf[tx_tail];
	tx_tail = (uint8_t)((tx_tail + 1u) & (RING - 1u));
}

static void uart_init(void)
{
	uint16_t ubrr = (uint16_t)(F_CPU / 16UL / BAUD - 1UL);
	UBRR0H = (uint8_t)(ubrr >> 8);
	UBRR0L = (uint8_t)ubrr;
	UCSR0A = 0;
	UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
	UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

static void put(uint8_t c)
{
	uint8_t next = (uint8_t)((tx_head + 1u) & (RING - 1u));
	while (next == tx_tail) {
		/* full: wait for the UDRE interrupt to make room */
	}
	tx_buf[tx_head] = c;
	tx_head = next;
	UCSR0B |= _BV(UDRIE0);
}

static int get(uint8_t *c)
{
	if (rx_head == rx_tail)
		return 0;
	*c = rx_buf[rx_tail];
	rx_tail = (uint8_t)((rx_tail + 1u) & (RING - 1u));
	return 1;
}

#ifdef TICKS
static volatile uint32_t ticks;

ISR(TIMER2_COMPA_vect)
{
	ticks++;
}

static void timer_init(void)
{
	TCCR2A = _BV(WGM21); /* CTC */
	OCR2A = 249;         /* 16 MHz / 64 / 250 = 1 kHz */
	TIMSK2 = _BV(OCIE2A);
	TCCR2B = _BV(CS22); /* clk/64 */
}

/* One profiled "step" of known length: stage 1 for 1000 cycles, stage 2 for 3000, stage 1
 * again for 500, then the end mark. Interrupts are off, so each stage takes its delay plus
 * its mark: an out, 1 cycle (an ldi more, if the compiler does not keep the number in a
 * register). */
static void marks(void)
{
	cli();
	GPIOR0 = 1;
	__builtin_avr_delay_cycles(1000);
	GPIOR0 = 2;
	__builtin_avr_delay_cycles(3000);
	GPIOR0 = 1;
	__builtin_avr_delay_cycles(500);
	GPIOR0 = 0;
	sei();
}
#endif

/* Sleep unless something arrived: the check and the sleep are atomic (sei; sleep). */
static void idle(void)
{
	cli();
	if (rx_head == rx_tail) {
		sleep_enable();
		sei();
		sleep_cpu();
		sleep_disable();
	}
	sei();
}

int main(void)
{
	uart_init();
	set_sleep_mode(SLEEP_MODE_IDLE);
#ifdef CRASH
	sei();
	put('X');
	while (tx_head != tx_tail || !(UCSR0A & _BV(TXC0))) {
	}
	((void (*)(void))0x3000)(); /* word address 0x3000 = byte 0x6000: erased flash */
#elif defined(STREAM)
	sei();
	for (;;) { /* STREAM_FRAME */
		put(0x05);
		for (uint8_t c = 'a'; c <= 'd'; c++)
			put(c);
		put(0x00);
	}
#elif defined(HALT)
	sei();
	put('H');
	while (tx_head != tx_tail || !(UCSR0A & _BV(TXC0))) {
	}
	cli();
	sleep_enable();
	sleep_cpu();
#endif
#ifdef TICKS
	timer_init();
	uint8_t busy = 0;
	volatile uint16_t work = 0;
#endif
	sei();
	for (;;) {
		uint8_t c;
		while (get(&c)) {
#ifdef TICKS
			if (c == 'T') {
				cli();
				uint32_t t = ticks;
				sei();
				put('T');
				for (uint8_t i = 0; i < 4; i++)
					put((uint8_t)(t >> (8u * i)));
				continue;
			}
			if (c == 'M')
				marks();
			if (c == 'B')
				busy = 1;
			else if (c == 'I')
				busy = 0;
#endif
			put(c);
		}
#ifdef TICKS
		if (busy) {
			for (uint8_t i = 0; i < 100; i++)
				work++;
			continue;
		}
#endif
		idle();
	}
}
#endif
