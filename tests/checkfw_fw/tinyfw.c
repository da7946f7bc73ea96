/*
 * tinyfw.c - the smallest firmware of docs/protocol.md, for the tests of hil-bench check-fw.
 *
 * No controller: every SENSOR is answered with duty 0. It speaks the protocol with the
 * bench's C codec (firmware/core/hil_proto.c) and nothing else of firmware/. Built as it
 * is it passes every check; each variant breaks one rule, and check-fw must say which:
 *
 *   -DNO_BOOT_HELLO   no unsolicited HELLO after reset
 *   -DSTEP_ON_REPEAT  a repeated SENSOR is a new sample (a second ACTUATE, a new seq)
 *   -DNO_FAILSAFE     frames stopping changes nothing
 *   -DIGNORE_STOP     STOP is counted and otherwise ignored (the timeout stops it later)
 *
 * ATmega328P at 16 MHz, 500,000 baud (U2X, UBRR 3), Timer0 1 ms tick.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>
#include <util/atomic.h>

#include "hil_proto.h"

#define RING          128u /* power of two */
#define FAILSAFE_MS   50u
#define FLAG_FAILSAFE 0x08u

static volatile uint8_t rx_buf[RING];
static volatile uint8_t rx_head, rx_tail;
static volatile uint32_t ms;
static hil_proto_decoder_t dec;
static hil_proto_msg_t rx, tx;
static uint16_t tx_seq;
static uint8_t failsafe = 1, error_code;
static uint16_t last_seq;
static uint32_t last_ms;
static uint8_t last_act[HIL_PROTO_MAX_WIRE], last_len;

ISR(USART_RX_vect)
{
	const uint8_t c = UDR0;
	const uint8_t next = (uint8_t)((rx_head + 1u) & (RING - 1u));
	if (next != rx_tail) {
		rx_buf[rx_head] = c;
		rx_head = next;
	}
}

ISR(TIMER0_COMPA_vect)
{
	ms++;
}

static uint32_t now_ms(void)
{
	uint32_t t;
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		t = ms;
	}
	return t;
}

static void put(const uint8_t *p, uint8_t n)
{
	while (n--) {
		while (!(UCSR0A & (1u << UDRE0))) {
		}
		UDR0 = *p++;
	}
}

static uint8_t send(uint8_t type, uint8_t *buf)
{
	tx.type = type;
	tx.seq = tx_seq++;
	const uint8_t n = (uint8_t)hil_proto_encode(&tx, buf, HIL_PROTO_MAX_WIRE);
	put(buf, n);
	return n;
}

static void hello(void)
{
	uint8_t buf[HIL_PROTO_MAX_WIRE];
	tx.u.hello.version = HIL_PROTO_VERSION;
	tx.u.hello.build_id = 0x7147u;
	tx.u.hello.param_hash = 0;
	tx.u.hello.f_cpu = F_CPU;
	tx.u.hello.mode = 0;
	send(HIL_PROTO_HELLO, buf);
}

static void status(void)
{
	uint8_t buf[HIL_PROTO_MAX_WIRE];
	tx.u.status.flags = failsafe ? FLAG_FAILSAFE : 0u;
	tx.u.status.uptime_ms = now_ms();
	tx.u.status.rx = dec.count;
	tx.u.status.error = error_code;
	tx.u.status.stack_free = 0;
	send(HIL_PROTO_STATUS, buf);
}

static void sensor(void)
{
#ifndef STEP_ON_REPEAT
	if (!failsafe && last_len && rx.seq == last_seq) {
		put(last_act, last_len);
		return;
	}
#endif
	last_seq = rx.seq;
	last_ms = now_ms();
	failsafe = 0;
	tx.u.actuate.echo_seq = rx.seq;
	tx.u.actuate.duty_l = 0;
	tx.u.actuate.duty_r = 0;
	tx.u.actuate.flags = 0;
	tx.u.actuate.cycles = 0;
	tx.u.actuate.pitch = 0.0f;
	tx.u.actuate.torque = 0.0f;
	tx.u.actuate.h_hat = 0.0f;
	last_len = send(HIL_PROTO_ACTUATE, last_act);
}

int main(void)
{
	UBRR0H = 0;
	UBRR0L = (uint8_t)(F_CPU / 8ul / 500000ul - 1ul);
	UCSR0A = (uint8_t)(1u << U2X0);
	UCSR0C = (uint8_t)((1u << UCSZ01) | (1u << UCSZ00));
	UCSR0B = (uint8_t)((1u << RXEN0) | (1u << TXEN0) | (1u << RXCIE0));
	TCCR0A = (uint8_t)(1u << WGM01);
	OCR0A = (uint8_t)(F_CPU / 64ul / 1000ul - 1ul);
	TCCR0B = (uint8_t)((1u << CS01) | (1u << CS00));
	TIMSK0 = (uint8_t)(1u << OCIE0A);
	hil_proto_decoder_init(&dec);
	sei();
#ifndef NO_BOOT_HELLO
	hello();
#endif
	for (;;) {
		while (rx_head != rx_tail) {
			const uint8_t b = rx_buf[rx_tail];
			rx_tail = (uint8_t)((rx_tail + 1u) & (RING - 1u));
			if (hil_proto_decoder_push(&dec, b, &rx) != HIL_PROTO_OK)
				continue;
			if (rx.type == HIL_PROTO_SENSOR)
				sensor();
			else if (rx.type == HIL_PROTO_HELLO_REQ)
				hello();
			else if (rx.type == HIL_PROTO_STATUS_REQ)
				status();
#ifndef IGNORE_STOP
			else if (rx.type == HIL_PROTO_STOP) {
				failsafe = 1;
				status();
			}
#endif
		}
#ifndef NO_FAILSAFE
		if (!failsafe && now_ms() - last_ms >= FAILSAFE_MS) {
			failsafe = 1;
			error_code = HIL_PROTO_ERR_TIMEOUT;
			status();
		}
#endif
		set_sleep_mode(SLEEP_MODE_IDLE);
		cli();
		if (rx_head == rx_tail) {
			sleep_enable();
			sei();
			sleep_cpu();
			sleep_disable();
		}
		sei();
	}
}
