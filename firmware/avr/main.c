/*
 * main.c - TWPTR controller firmware for the ATmega328P (Arduino Uno/Nano, 16 MHz).
 *
 * The main loop decodes frames from the UART ring buffer. On SENSOR it runs the controller
 * core, drives the motor PWM and answers ACTUATE with the control step's Timer1 cycle count;
 * otherwise it sleeps (idle) until the next interrupt. HELLO at boot and on request.
 * Failsafe: no valid SENSOR for 50 ms of the MCU's own time -> duty 0, STATUS says so; the
 * next valid SENSOR resumes control from a reset controller state (no torque jump).
 *
 * Timers: Timer0 1 ms tick (failsafe, uptime), Timer1 free-running at F_CPU/8 (control-step
 * cycle counts with 8-cycle resolution; it wraps after 524,288 cycles, over three periods,
 * so no overflow interrupt wakes the CPU), Timer2 motor PWM (OC2A left, OC2B right;
 * direction on PD4 left, PD7 right).
 */
#include "target_gen.h" /* F_CPU, HIL_PERIOD_CYCLES of this build */

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "hil_core.h"
#include "hil_proto.h"
#include "params_gen.h"
#include "uart.h"

/* The build's fixed-point constants are hil_fxk_t's, field for field. */
typedef char hil_fxk_matches[sizeof(HIL_FXK) == sizeof(hil_fxk_t) ? 1 : -1];

#ifndef HIL_BUILD_ID
#define HIL_BUILD_ID 0ul
#endif
#define FAILSAFE_MS 50u
#define STACK_PAINT 0xC5u

static hil_ctrl_t ctrl;
static hil_proto_decoder_t dec;
static hil_proto_msg_t rx_msg;
static hil_proto_msg_t tx_msg;
static uint16_t tx_seq;
static volatile uint32_t ms_ticks;
static uint8_t error_code;
static uint8_t last_flags;
static uint8_t failsafe = 1; /* no valid SENSOR yet */
static uint32_t last_sensor_ms;
/* The last ACTUATE as sent, for a SENSOR that comes again (a duplicated frame on the link):
 * it is answered with the same bytes, and the controller does not step twice. */
static uint8_t last_act[HIL_PROTO_MAX_WIRE];
static uint8_t last_act_len;
static uint16_t last_sensor_seq;
uint8_t mcusr_at_boot __attribute__((section(".noinit")));

/* ---- stack high-water mark: paint the free RAM before main, count what stays painted ---- */
extern uint8_t _end;
extern uint8_t __stack;

void paint_stack(void) __attribute__((naked, used, section(".init3")));
void paint_stack(void)
{
	uint8_t *p = &_end;
	while (p <= &__stack)
		*p++ = STACK_PAINT;
}

/* Bytes between the end of static data and the deepest stack use so far. */
uint16_t stack_free(void)
{
	const uint8_t *p = &_end;
	while (p <= &__stack && *p == STACK_PAINT)
		p++;
	return (uint16_t)(p - &_end);
}

/* Save and clear the reset cause before the watchdog can fire again. */
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
	mcusr_at_boot = MCUSR;
	MCUSR = 0;
	wdt_disable();
}

ISR(TIMER0_COMPA_vect)
{
	ms_ticks++;
}

static uint32_t now_ms(void)
{
	uint32_t t;
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		t = ms_ticks;
	}
	return t;
}

static uint16_t timer1_now(void)
{
	uint16_t t;
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		t = TCNT1;
	} /* 16-bit read: TEMP register */
	return t;
}

static void timers_init(void)
{
	TCCR0A = (uint8_t)(1u << WGM01); /* CTC */
	OCR0A = (uint8_t)(F_CPU / 64ul / 1000ul - 1ul);
	TCCR0B = (uint8_t)((1u << CS01) | (1u << CS00)); /* clk/64 */
	TIMSK0 = (uint8_t)(1u << OCIE0A);
	TCCR1A = 0;
	TCCR1B = (uint8_t)(1u << CS11); /* clk/8 */
	/* Timer2 fast PWM, non-inverting on OC2A (PB3) and OC2B (PD3), clk/8: 7.8 kHz. */
	TCCR2A = (uint8_t)((1u << COM2A1) | (1u << COM2B1) | (1u << WGM21) | (1u << WGM20));
	TCCR2B = (uint8_t)(1u << CS21);
	OCR2A = 0;
	OCR2B = 0;
	DDRB |= (uint8_t)(1u << PB3);
	DDRD |= (uint8_t)((1u << PD3) | (1u << PD4) | (1u << PD7));
}

static void set_motors(int16_t left, int16_t right)
{
	const uint16_t l = (uint16_t)(left < 0 ? -left : left);
	const uint16_t r = (uint16_t)(right < 0 ? -right : right);
	OCR2A = (uint8_t)(l >> 7);
	OCR2B = (uint8_t)(r >> 7);
	if (left < 0)
		PORTD |= (uint8_t)(1u << PD4);
	else
		PORTD &= (uint8_t) ~(1u << PD4);
	if (right < 0)
		PORTD |= (uint8_t)(1u << PD7);
	else
		PORTD &= (uint8_t) ~(1u << PD7);
}

/* Encode tx_msg as a frame of the given type, send it and keep its bytes in buf (room for
 * HIL_PROTO_MAX_WIRE); returns their number. The COBS bytes go out as they are made: the
 * first once the raw frame and its CRC are ready, each next one while the USART sends the
 * one before. The same bytes as hil_proto_encode's (the same encoder, a byte at a time). */
static uint8_t send_into(uint8_t type, uint8_t *buf)
{
	uint8_t raw[HIL_PROTO_MAX_RAW];
	hil_proto_cobs_t cobs;
	uint8_t n = 0;
	int b;

	tx_msg.type = type;
	tx_msg.seq = tx_seq++;
	hil_proto_cobs_begin(&cobs, raw, hil_proto_raw_frame(&tx_msg, raw));
	while ((b = hil_proto_cobs_next(&cobs)) >= 0) {
		buf[n++] = (uint8_t)b;
		uart_putc((uint8_t)b);
	}
	buf[n++] = 0;
	uart_putc(0);
	return n;
}

static void send(uint8_t type)
{
	uint8_t buf[HIL_PROTO_MAX_WIRE];
	send_into(type, buf);
}

static void send_hello(void)
{
	tx_msg.u.hello.version = HIL_PROTO_VERSION;
	tx_msg.u.hello.build_id = HIL_BUILD_ID;
	tx_msg.u.hello.param_hash = hil_params_hash(&HIL_PARAMS);
	tx_msg.u.hello.f_cpu = F_CPU;
	tx_msg.u.hello.mode = HIL_PARAMS.mode;
	send(HIL_PROTO_HELLO);
}

static void send_status(void)
{
	tx_msg.u.status.flags = (uint8_t)(last_flags | (failsafe ? HIL_FLAG_FAILSAFE : 0u));
	tx_msg.u.status.uptime_ms = now_ms();
	tx_msg.u.status.rx = dec.count;
	tx_msg.u.status.error = error_code;
	tx_msg.u.status.stack_free = stack_free();
	send(HIL_PROTO_STATUS);
}

static void on_sensor(const hil_proto_msg_t *m)
{
	hil_sensor_t s;
	hil_output_t out;
	if (!failsafe && last_act_len && m->seq == last_sensor_seq) {
		uart_write(last_act, last_act_len); /* the same sample again: the same answer */
		return;
	}
	last_sensor_seq = m->seq;
	last_sensor_ms = now_ms(); /* the failsafe counts from the frame's arrival */
	if (failsafe) {
		hil_ctrl_reset(&ctrl); /* resume from a clean state, not from stale history */
		failsafe = 0;
	}
	s.gyro = m->u.sensor.gyro;
	s.acc_x = m->u.sensor.acc_x;
	s.acc_z = m->u.sensor.acc_z;
	s.pad = 0;
	s.enc_l = m->u.sensor.enc_l;
	s.enc_r = m->u.sensor.enc_r;
	const uint16_t t0 = timer1_now();
	hil_ctrl_step(&ctrl, &s, &out);
	const uint32_t cycles = 8ul * (uint16_t)(timer1_now() - t0);
	set_motors(out.duty[0], out.duty[1]);
	if (cycles > HIL_PERIOD_CYCLES)
		error_code = HIL_PROTO_ERR_STEP_OVERRUN;
	last_flags = out.flags;

	hil_proto_actuate_t *a = &tx_msg.u.actuate;
	a->echo_seq = m->seq;
	a->duty_l = out.duty[0];
	a->duty_r = out.duty[1];
	a->flags = out.flags;
	a->cycles = cycles;
	a->pitch = hil_q_float(out.pitch, HIL_Q_ANGLE);
	a->torque = hil_q_float(out.tau_cmd, HIL_Q_TORQUE);
	a->h_hat = hil_q_float(out.h_hat, HIL_Q_ACCEL);
	last_act_len = send_into(HIL_PROTO_ACTUATE, last_act);
}

static void check_failsafe(void)
{
	if (failsafe)
		return;
	if (now_ms() - last_sensor_ms >= FAILSAFE_MS) {
		failsafe = 1;
		set_motors(0, 0);
		error_code = HIL_PROTO_ERR_TIMEOUT;
		send_status();
	}
}

static void on_frame(const hil_proto_msg_t *m)
{
	if (m->type == HIL_PROTO_SENSOR) {
		on_sensor(m);
	} else if (m->type == HIL_PROTO_HELLO_REQ) {
		send_hello();
	} else if (m->type == HIL_PROTO_STATUS_REQ) {
		send_status();
	} else if (m->type == HIL_PROTO_STOP) {
		set_motors(0, 0);
		failsafe = 1;
		send_status();
	}
	wdt_reset();
}

/* Bytes have come: take them with the RX interrupt off (uart.h: at 2 Mbaud the interrupt
 * alone takes most of the 80 cycles a byte lasts, and a pass of the main loop more), first
 * what the ring holds, then, while a frame is in progress, each byte as the USART gets it.
 * Ends after a valid frame (handled once the interrupt is back on); with the ring empty and
 * no frame in progress; when no byte comes for two byte times (a frame cut short: the
 * interrupt takes over again); or after the longest frame's worth of bytes, for the main
 * loop's watchdog reset and failsafe check. */
static void receive(void)
{
	hil_proto_result_t r = HIL_PROTO_NONE;
	uint8_t n = HIL_PROTO_MAX_WIRE;
	uint8_t b;

	uart_rx_poll_begin();
	while (r != HIL_PROTO_OK && n && uart_getc(&b)) {
		r = hil_proto_decoder_push(&dec, b, &rx_msg);
		n--;
	}
	while (r != HIL_PROTO_OK && n && hil_proto_decoder_in_frame(&dec) && uart_rx_wait(&b)) {
		r = hil_proto_decoder_push(&dec, b, &rx_msg);
		n--;
	}
	uart_rx_poll_end();
	if (r == HIL_PROTO_OK)
		on_frame(&rx_msg);
}

int main(void)
{
	if (mcusr_at_boot & (1u << WDRF))
		error_code = HIL_PROTO_ERR_WATCHDOG;
	if (hil_params_hash(&HIL_PARAMS) != HIL_PARAMS_HASH)
		error_code = HIL_PROTO_ERR_PARAMS;
	/* the constants in fixed point, computed from HIL_PARAMS by the host at build time: no
	 * float arithmetic in this image but the diagnostics of ACTUATE */
	memcpy_P(&ctrl.k, HIL_FXK, sizeof(ctrl.k));
	hil_ctrl_start(&ctrl, &HIL_PARAMS);
	hil_proto_decoder_init(&dec);
	timers_init();
	uart_init();
	wdt_enable(WDTO_120MS);
	sei();
	send_hello();

	for (;;) {
		wdt_reset();
		if (uart_rx_pending())
			receive();
		if (uart_rx_overruns && error_code == HIL_PROTO_ERR_NONE) {
			error_code = HIL_PROTO_ERR_RX_OVERRUN;
		}
		check_failsafe();
		/* Sleep until the next interrupt (a byte, the 1 ms tick) unless a byte is waiting. */
		set_sleep_mode(SLEEP_MODE_IDLE);
		cli();
		if (!uart_rx_pending()) {
			uart_rx_wake_arm(1);
			sleep_enable();
			sei();
			sleep_cpu();
			sleep_disable();
			cli();
			uart_rx_wake_arm(0);
		}
		sei();
	}
}
