/*
 * hil_proto.c - frame encoder and streaming decoder of the wire protocol (docs/protocol.md).
 */
#include "hil_proto.h"

#include <string.h>
#ifdef __AVR__
#include <util/crc16.h>
#endif

/* The float fields are sent as IEEE-754 binary32; avr-gcc's float (and double) is that. */
typedef char hil_proto_float_is_32_bits[(sizeof(float) == 4) ? 1 : -1];

/* ---- CRC ---------------------------------------------------------------------------- */

uint16_t hil_proto_crc16(uint16_t crc, const uint8_t *data, size_t len)
{
	size_t i;
#ifdef __AVR__
	/* avr-libc's CRC-CCITT step (polynomial 0x1021, MSB first: the same CRC as the loop
	 * below) in hand-written assembly, ~8x faster: a frame's CRC took 0.2 ms at 16 MHz. */
	for (i = 0; i < len; i++)
		crc = _crc_xmodem_update(crc, data[i]);
#else
	/* Bitwise, no table. */
	uint8_t bit;
	for (i = 0; i < len; i++) {
		crc = (uint16_t)(crc ^ ((uint16_t)data[i] << 8));
		for (bit = 0; bit < 8; bit++) {
			if (crc & 0x8000u)
				crc = (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u);
			else
				crc = (uint16_t)(crc << 1);
		}
	}
#endif
	return crc;
}

/* ---- COBS --------------------------------------------------------------------------- */

size_t hil_proto_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap)
{
	size_t code_pos = 0; /* where the current block's code byte goes */
	size_t out = 1;
	uint8_t code = 1; /* 1 + data bytes in the current block */
	size_t i;

	if (cap < 1)
		return 0;
	for (i = 0; i < n; i++) {
		if (src[i] != 0) {
			if (out >= cap)
				return 0;
			dst[out++] = src[i];
			code++;
		}
		/* A zero closes the block; so does a full one (254 data bytes, which implies no
		 * zero), but only if input follows, so a run ending the input needs no extra 0x01
		 * (canonical). */
		if (src[i] == 0 || (code == 0xFFu && i + 1 < n)) {
			dst[code_pos] = code;
			code_pos = out;
			code = 1;
			if (out >= cap)
				return 0;
			out++;
		}
	}
	dst[code_pos] = code;
	return out;
}

/* ---- little-endian fields ----------------------------------------------------------- */

static void put_u16(uint8_t *p, uint16_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
	p[2] = (uint8_t)(v >> 16);
	p[3] = (uint8_t)(v >> 24);
}

static void put_f32(uint8_t *p, float f)
{
	uint32_t v;
	memcpy(&v, &f, sizeof v);
	put_u32(p, v);
}

static uint16_t get_u16(const uint8_t *p)
{
	return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static uint32_t get_u32(const uint8_t *p)
{
	return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's complement on every target we build for (conversion is implementation-defined in
 * C99, modulo 2^N in gcc and clang). */
static int16_t get_i16(const uint8_t *p)
{
	return (int16_t)get_u16(p);
}

static int32_t get_i32(const uint8_t *p)
{
	return (int32_t)get_u32(p);
}

static float get_f32(const uint8_t *p)
{
	uint32_t v = get_u32(p);
	float f;
	memcpy(&f, &v, sizeof f);
	return f;
}

/* ---- messages ----------------------------------------------------------------------- */

/* hil_proto_payload_len(), pack_payload() and unpack_payload(), generated from the message
 * table (hil_bench/link/messages.py) with the helpers above. */
#include "hil_proto_pack_gen.h"

size_t hil_proto_encode(const hil_proto_msg_t *msg, uint8_t *out, size_t cap)
{
	uint8_t raw[HIL_PROTO_MAX_RAW];
	int plen = hil_proto_payload_len(msg->type);
	size_t n, enc;
	uint16_t crc;

	if (plen < 0)
		return 0;
	raw[0] = msg->type;
	put_u16(raw + 1, msg->seq);
	pack_payload(msg, raw + HIL_PROTO_HEADER_LEN);
	n = HIL_PROTO_HEADER_LEN + (size_t)plen;
	crc = hil_proto_crc16(HIL_PROTO_CRC_INIT, raw, n);
	put_u16(raw + n, crc);
	n += HIL_PROTO_CRC_LEN;

	if (cap < 1)
		return 0;
	enc = hil_proto_cobs_encode(raw, n, out, cap - 1); /* keep room for the delimiter */
	if (enc == 0)
		return 0;
	out[enc] = 0;
	return enc + 1;
}

/* ---- streaming decoder -------------------------------------------------------------- */

static void start_frame(hil_proto_decoder_t *d)
{
	d->len = 0;
	d->enc_len = 0;
	d->left = 0;
	d->code = 0;
	d->discard = 0;
}

void hil_proto_decoder_init(hil_proto_decoder_t *d)
{
	memset(d, 0, sizeof *d);
}

static void append(hil_proto_decoder_t *d, uint8_t v)
{
	/* Cannot overflow: each COBS byte yields at most one decoded byte and the first yields
	 * none, so len < enc_len <= HIL_PROTO_MAX_ENC = sizeof buf + 1. Checked all the same. */
	if (d->len < sizeof d->buf)
		d->buf[d->len++] = v;
}

/* A delimiter ended a frame whose COBS blocks were all complete: check and parse it. */
static hil_proto_result_t finish(hil_proto_decoder_t *d, hil_proto_msg_t *msg)
{
	size_t body;
	uint16_t crc;
	int plen;

	if (d->len < HIL_PROTO_MIN_RAW)
		return HIL_PROTO_E_FRAMING;
	body = (size_t)d->len - HIL_PROTO_CRC_LEN;
	crc = hil_proto_crc16(HIL_PROTO_CRC_INIT, d->buf, body);
	if (crc != get_u16(d->buf + body))
		return HIL_PROTO_E_CRC;
	plen = hil_proto_payload_len(d->buf[0]);
	if (plen < 0)
		return HIL_PROTO_E_UNKNOWN;
	if ((size_t)plen != body - HIL_PROTO_HEADER_LEN)
		return HIL_PROTO_E_FRAMING;
	msg->type = d->buf[0];
	msg->seq = get_u16(d->buf + 1);
	unpack_payload(msg->type, d->buf + HIL_PROTO_HEADER_LEN, msg);
	return HIL_PROTO_OK;
}

static hil_proto_result_t count(hil_proto_decoder_t *d, hil_proto_result_t r)
{
	switch (r) {
	case HIL_PROTO_OK: d->count.frames_ok++; break;
	case HIL_PROTO_E_CRC: d->count.crc_errors++; break;
	case HIL_PROTO_E_FRAMING: /* fall through */
	case HIL_PROTO_E_OVERSIZE: d->count.framing_errors++; break;
	case HIL_PROTO_E_UNKNOWN: d->count.unknown_types++; break;
	case HIL_PROTO_NONE: break;
	}
	return r;
}

hil_proto_result_t hil_proto_decoder_push(hil_proto_decoder_t *d, uint8_t byte,
                                          hil_proto_msg_t *msg)
{
	hil_proto_result_t r;

	if (byte == 0) { /* delimiter: the frame in progress ends here */
		if (d->discard || d->enc_len == 0)
			r = HIL_PROTO_NONE; /* oversize was counted already; or an idle delimiter */
		else if (d->left != 0)
			r = HIL_PROTO_E_FRAMING; /* the last COBS block was cut short */
		else
			r = finish(d, msg);
		start_frame(d);
		return count(d, r);
	}
	if (d->discard)
		return HIL_PROTO_NONE;
	if (d->enc_len >= HIL_PROTO_MAX_ENC) {
		d->discard = 1;
		return count(d, HIL_PROTO_E_OVERSIZE);
	}
	d->enc_len++;
	if (d->left == 0) { /* a code byte starts the next block */
		if (d->code != 0 && d->code != 0xFFu)
			append(d, 0); /* the zero that ended the previous block */
		d->code = byte;
		d->left = (uint8_t)(byte - 1u);
	} else {
		append(d, byte);
		d->left--;
	}
	return HIL_PROTO_NONE;
}

void hil_proto_abi(hil_proto_abi_t *abi)
{
	abi->msg = (uint16_t)sizeof(hil_proto_msg_t);
	abi->decoder = (uint16_t)sizeof(hil_proto_decoder_t);
	abi->off_u = (uint16_t)offsetof(hil_proto_msg_t, u);
}
