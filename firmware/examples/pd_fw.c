/*
 * A foreign firmware for the bench's tests: a PD pitch balancer for the ATmega328P at
 * 16 MHz, written from docs/protocol.md and docs/own-firmware.md alone. It shares no code
 * with firmware/ on purpose: it is what a team with its own firmware would bring.
 *
 *   - framing: its own COBS, CRC-16/CCITT-FALSE and frame parser (protocol.md 1-2);
 *   - HELLO at boot (seq 0) and on HELLO_REQ, param_hash 0 and mode 0 (none of the bench's
 *     controllers: this one is its own);
 *   - SENSOR -> ACTUATE echoing the seq; a repeated SENSOR gets a byte copy of the last
 *     ACTUATE; STATUS on STATUS_REQ; STOP zeroes the duty and enters the failsafe;
 *   - the 50 ms failsafe on Timer2 (1 ms tick), with an unsolicited STATUS (error 3);
 *   - control: complementary filter of gyro and accelerometer for the pitch, a PD on it
 *     plus a little wheel-speed damping, then the series motor inverted to a duty.
 *
 * Build: avr-gcc -mmcu=atmega328p -DF_CPU=16000000UL -DBAUD=500000 -Os -o pd_fw.elf
 *        pd_fw.c -lm   (hil_bench/pd_example.py does this). -DPERIOD_S=0.002f and
 *        -DALPHA=0.996f build it for another sample rate (here 500 Hz, the same 0.49 s
 *        filter time constant).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#ifndef BAUD
#define BAUD 500000UL
#endif

/* protocol.md section 3 */
#define T_HELLO_REQ  0x01
#define T_SENSOR     0x02
#define T_STATUS_REQ 0x03
#define T_STOP       0x04
#define T_HELLO      0x81
#define T_ACTUATE    0x82
#define T_STATUS     0x83
#define SENSOR_LEN   18
#define MAX_ENC      62 /* longest COBS frame without its delimiter */
#define MAX_RAW      61
#define F_BALANCING  0x01
#define F_SATURATED  0x02
#define F_TILT       0x04
#define F_FAILSAFE   0x08
#define E_OVERRUN    1
#define E_TIMEOUT    3
#define MY_MODE      0            /* not one of the bench's controllers */
#define MY_BUILD_ID  0x50443031UL /* "PD01" */
#define FAILSAFE_MS  50

/* The vehicle (config/vehicle.toml) and sensor scales (docs/own-firmware.md). */
#ifndef PERIOD_S
#define PERIOD_S 0.01f /* the bench's sample period [s] */
#endif
#define GYRO_LSB_PER_DPS 65.5f
#define RAD_PER_COUNT    (6.2831853f / 4096.0f)
#define MOTOR_K          0.03f /* series motor: torque = K i|i| per wheel [N m/A^2] */
#define MOTOR_R          0.15f
#define V_BAT            48.0f
#define I_MAX            80.0f
#define TILT_CUTOFF_RAD  0.436f /* 25 deg: the platform is on the ground */

/* Gains, tuned in lockstep runs against the bench (paper-delay2, push). */
#define KP 3000.0f /* [N m/rad] */
#define KD 800.0f  /* [N m s/rad] */
#define KV 20.0f   /* [N m s/rad] of wheel speed over ground */
#ifndef ALPHA
#define ALPHA 0.98f /* complementary filter: gyro weight per period (tau 0.49 s at 100 Hz) */
#endif

/* --- time: Timer2 1 ms tick, Timer1 counts cycles of the control step --------------- */
static volatile uint32_t ms_now;
static volatile uint16_t t1_overflows;

ISR(TIMER2_COMPA_vect)
{
	ms_now++;
}
ISR(TIMER1_OVF_vect)
{
	t1_overflows++;
}

static uint32_t millis(void)
{
	uint32_t v;
	uint8_t s = SREG;
	cli();
	v = ms_now;
	SREG = s;
	return v;
}

static uint32_t cycles_now(void)
{
	uint16_t lo, hi;
	uint8_t s = SREG;
	cli();
	lo = TCNT1;
	hi = t1_overflows;
	if ((TIFR1 & _BV(TOV1)) && lo < 0x8000) {
		hi++; /* an overflow not yet serviced */
	}
	SREG = s;
	return ((uint32_t)hi << 16) | lo;
}

/* --- UART0: interrupt-driven receive into a ring, blocking transmit ------------------ */
static volatile uint8_t rx_ring[128];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t last_error;

ISR(USART_RX_vect)
{
	uint8_t st = UCSR0A;
	uint8_t c = UDR0;
	uint8_t next = (uint8_t)((rx_head + 1) & 127);
	if ((st & _BV(DOR0)) || next == rx_tail) {
		last_error = E_OVERRUN;
	}
	if (next != rx_tail) {
		rx_ring[rx_head] = c;
		rx_head = next;
	}
}

static void uart_init(void)
{
	UCSR0A = _BV(U2X0);
	UBRR0 = (uint16_t)(F_CPU / (8UL * BAUD) - 1UL);
	UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
	UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
}

static void uart_put(uint8_t c)
{
	while (!(UCSR0A & _BV(UDRE0))) {
	}
	UDR0 = c;
}

/* --- framing ------------------------------------------------------------------------- */
static uint16_t crc16(const uint8_t *p, uint8_t n)
{
	uint16_t crc = 0xFFFF;
	while (n--) {
		crc ^= (uint16_t)(*p++) << 8;
		for (uint8_t b = 0; b < 8; b++) {
			crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
		}
	}
	return crc;
}

/* COBS-encodes raw[0..n) into out (n + 1 bytes); returns the length. */
static uint8_t cobs_encode(const uint8_t *raw, uint8_t n, uint8_t *out)
{
	uint8_t code_at = 0, len = 1, code = 1;
	for (uint8_t i = 0; i < n; i++) {
		if (raw[i] == 0) {
			out[code_at] = code;
			code_at = len++;
			code = 1;
		} else {
			out[len++] = raw[i];
			code++;
		}
	}
	out[code_at] = code;
	return len;
}

/* Decodes enc[0..n) into raw; returns the raw length, or -1 when a block runs past the end. */
static int8_t cobs_decode(const uint8_t *enc, uint8_t n, uint8_t *raw)
{
	uint8_t i = 0, len = 0;
	while (i < n) {
		uint8_t code = enc[i++];
		if (code == 0 || i + code - 1 > n) {
			return -1;
		}
		for (uint8_t j = 1; j < code; j++) {
			raw[len++] = enc[i++];
		}
		if (code != 0xFF && i < n) {
			raw[len++] = 0;
		}
	}
	return (int8_t)len;
}

static uint16_t tx_seq;
static uint8_t last_actuate[MAX_ENC + 1];
static uint8_t last_actuate_len;

static void put_u16(uint8_t *p, uint16_t v)
{
	memcpy(p, &v, 2);
} /* AVR is little-endian */
static void put_u32(uint8_t *p, uint32_t v)
{
	memcpy(p, &v, 4);
}

/* Sends type + payload as a frame with the next seq; keeps a copy in keep (if not NULL). */
static void send_frame(uint8_t type, const uint8_t *payload, uint8_t n, uint8_t *keep,
                       uint8_t *keep_len)
{
	uint8_t raw[MAX_RAW], enc[MAX_ENC + 1];
	raw[0] = type;
	put_u16(raw + 1, tx_seq++);
	memcpy(raw + 3, payload, n);
	uint16_t crc = crc16(raw, (uint8_t)(n + 3));
	put_u16(raw + 3 + n, crc);
	uint8_t len = cobs_encode(raw, (uint8_t)(n + 5), enc);
	enc[len++] = 0;
	for (uint8_t i = 0; i < len; i++) {
		uart_put(enc[i]);
	}
	if (keep) {
		memcpy(keep, enc, len);
		*keep_len = len;
	}
}

/* --- state ---------------------------------------------------------------------------- */
static uint32_t frames_ok, crc_errors, framing_errors, unknown_types;
static uint8_t failsafe = 1, flags;
static uint16_t last_sensor_seq;
static uint32_t last_sensor_ms;
static uint16_t stack_free;

extern uint8_t __heap_start;

/* Stack painting: everything between static data and the stack gets 0xA5 at boot. */
static void paint_stack(void)
{
	uint8_t *p = &__heap_start;
	uint8_t *sp = (uint8_t *)SP;
	while (p < sp - 16) {
		*p++ = 0xA5;
	}
}

static void measure_stack(void)
{
	uint16_t n = 0;
	const uint8_t *p = &__heap_start;
	while (p[n] == 0xA5 && (uint16_t)(p + n) < RAMEND) {
		n++;
	}
	stack_free = n;
}

static void send_hello(void)
{
	uint8_t p[14];
	p[0] = 1; /* protocol version */
	put_u32(p + 1, MY_BUILD_ID);
	put_u32(p + 5, 0); /* param_hash: not built from the bench's config */
	put_u32(p + 9, F_CPU);
	p[13] = MY_MODE;
	send_frame(T_HELLO, p, sizeof p, NULL, NULL);
}

static void send_status(uint8_t err)
{
	uint8_t p[24];
	measure_stack();
	p[0] = (uint8_t)(flags | (failsafe ? F_FAILSAFE : 0));
	put_u32(p + 1, millis());
	put_u32(p + 5, frames_ok);
	put_u32(p + 9, crc_errors);
	put_u32(p + 13, framing_errors);
	put_u32(p + 17, unknown_types);
	p[21] = err;
	put_u16(p + 22, stack_free);
	send_frame(T_STATUS, p, sizeof p, NULL, NULL);
}

/* --- control -------------------------------------------------------------------------- */
static float pitch_est, wheel_speed; /* [rad], body-relative wheel speed [rad/s] */
static int32_t last_enc;

static float clampf(float v, float lo, float hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

/* One control step from a SENSOR payload; returns the duty (Q15) and fills the diagnostics. */
static int16_t control(const uint8_t *s, float *torque_out)
{
	int16_t gyro, acc_x, acc_z;
	int32_t enc_l, enc_r;
	memcpy(&gyro, s + 4, 2);
	memcpy(&acc_x, s + 6, 2);
	memcpy(&acc_z, s + 8, 2);
	memcpy(&enc_l, s + 10, 4);
	memcpy(&enc_r, s + 14, 4);
	/* gyro: + leaning forward; accelerometer: acc_x < 0 leaning forward (gravity). */
	float rate = (float)gyro * (0.017453293f / GYRO_LSB_PER_DPS);
	float acc_pitch = atan2f(-(float)acc_x, (float)acc_z);
	int32_t enc = (int32_t)(((int64_t)enc_l + enc_r) / 2);
	if (failsafe) { /* a reset controller: start from the accelerometer */
		pitch_est = acc_pitch;
		wheel_speed = 0.0f;
		last_enc = enc;
	}
	pitch_est = ALPHA * (pitch_est + rate * PERIOD_S) + (1.0f - ALPHA) * acc_pitch;
	/* counts = (x/r - pitch) * cpr / 2 pi: their rate is the wheel speed relative to the body */
	float w_rel = (float)(int32_t)((uint32_t)enc - (uint32_t)last_enc) * (RAD_PER_COUNT / PERIOD_S);
	last_enc = enc;
	wheel_speed = 0.7f * wheel_speed + 0.3f * w_rel;
	float ground = wheel_speed + rate; /* x'/r */
	flags = F_BALANCING;
	if (fabsf(pitch_est) > TILT_CUTOFF_RAD) {
		flags = F_TILT;
		*torque_out = 0.0f;
		return 0;
	}
	float tau = KP * pitch_est + KD * rate + KV * ground; /* both wheels; + drives forward */
	*torque_out = tau;
	/* series motor per wheel: tau/2 = K i|i|; steady V = R i + K |i| w */
	float tw = 0.5f * tau;
	float i = sqrtf(fabsf(tw) / MOTOR_K);
	if (i > I_MAX) {
		i = I_MAX;
		flags |= F_SATURATED;
	}
	if (tw < 0.0f) {
		i = -i;
	}
	float duty = (MOTOR_R * i + MOTOR_K * fabsf(i) * wheel_speed) / V_BAT;
	if (fabsf(duty) > 1.0f) {
		flags |= F_SATURATED;
		duty = clampf(duty, -1.0f, 1.0f);
	}
	return (int16_t)lroundf(duty * 32767.0f);
}

static void on_sensor(uint16_t seq, const uint8_t *s)
{
	if (!failsafe && seq == last_sensor_seq && last_actuate_len) {
		for (uint8_t i = 0; i < last_actuate_len; i++) {
			uart_put(last_actuate[i]); /* the same bytes, header seq included */
		}
		return;
	}
	uint32_t c0 = cycles_now();
	float torque = 0.0f;
	int16_t duty = control(s, &torque);
	uint32_t cycles = cycles_now() - c0;
	float pitch = pitch_est, h_hat = 0.0f;
	uint8_t p[23];
	put_u16(p, seq);
	memcpy(p + 2, &duty, 2);
	memcpy(p + 4, &duty, 2);
	p[6] = flags;
	put_u32(p + 7, cycles);
	memcpy(p + 11, &pitch, 4);
	memcpy(p + 15, &torque, 4);
	memcpy(p + 19, &h_hat, 4);
	failsafe = 0;
	last_sensor_seq = seq;
	last_sensor_ms = millis();
	send_frame(T_ACTUATE, p, sizeof p, last_actuate, &last_actuate_len);
}

/* The payload length of each type of protocol.md section 3, -1 for a type it does not have. */
static int8_t payload_len(uint8_t type)
{
	switch (type) {
	case T_HELLO_REQ:
	case T_STATUS_REQ:
	case T_STOP: return 0;
	case T_SENSOR: return SENSOR_LEN;
	case T_HELLO: return 14;
	case T_ACTUATE: return 23;
	case T_STATUS: return 24;
	default: return -1;
	}
}

static void on_frame(const uint8_t *enc, uint8_t n)
{
	uint8_t raw[MAX_RAW];
	int8_t len = cobs_decode(enc, n, raw);
	if (len < 5) {
		framing_errors++;
		return;
	}
	uint16_t crc;
	memcpy(&crc, raw + len - 2, 2);
	if (crc16(raw, (uint8_t)(len - 2)) != crc) {
		crc_errors++;
		return;
	}
	uint8_t type = raw[0];
	if (payload_len(type) < 0) {
		unknown_types++;
		return;
	}
	if (len - 5 != payload_len(type)) {
		framing_errors++;
		return;
	}
	frames_ok++;
	uint16_t seq;
	memcpy(&seq, raw + 1, 2);
	switch (type) {
	case T_HELLO_REQ: send_hello(); break;
	case T_SENSOR: on_sensor(seq, raw + 3); break;
	case T_STATUS_REQ: send_status(last_error); break;
	case T_STOP:
		failsafe = 1; /* duty 0: no ACTUATE until the next SENSOR */
		send_status(last_error);
		break;
	}
}

static uint8_t rx_frame[MAX_ENC];
static uint8_t rx_len, rx_dropping;

static void on_byte(uint8_t c)
{
	if (c == 0) {
		if (!rx_dropping && rx_len) {
			on_frame(rx_frame, rx_len);
		}
		rx_len = 0;
		rx_dropping = 0;
	} else if (!rx_dropping) {
		if (rx_len == MAX_ENC) {
			framing_errors++; /* oversize: drop up to the next 0x00 */
			rx_dropping = 1;
		} else {
			rx_frame[rx_len++] = c;
		}
	}
}

int main(void)
{
	paint_stack();
	uart_init();
	TCCR2A = _BV(WGM21); /* CTC, 16 MHz / 64 / 250 = 1 kHz */
	OCR2A = 249;
	TCCR2B = _BV(CS22);
	TIMSK2 = _BV(OCIE2A);
	TCCR1A = 0;
	TCCR1B = _BV(CS10); /* free running at F_CPU */
	TIMSK1 = _BV(TOIE1);
	set_sleep_mode(SLEEP_MODE_IDLE);
	sei();
	send_hello();
	for (;;) {
		cli();
		if (rx_head == rx_tail) {
			sleep_enable();
			sei();
			sleep_cpu(); /* the RX or the timer interrupt wakes it */
			sleep_disable();
		}
		sei();
		while (rx_head != rx_tail) {
			uint8_t c = rx_ring[rx_tail];
			rx_tail = (uint8_t)((rx_tail + 1) & 127);
			on_byte(c);
		}
		if (!failsafe && millis() - last_sensor_ms >= FAILSAFE_MS) {
			failsafe = 1; /* duty 0 */
			last_error = E_TIMEOUT;
			send_status(E_TIMEOUT);
		}
	}
}
