/*
 * hil_proto.c - frame encoder and streaming decoder of the wire protocol (docs/protocol.md).
 */
#include "hil_proto.h"

#include <string.h>
#if defined(__GNUC__)
#define HIL_PROTO_INLINE inline __attribute__((always_inline))
#else
#define HIL_PROTO_INLINE inline
#endif
#ifdef __AVR__
#include <avr/pgmspace.h>
/* Constant tables stay in flash (the AVR is a Harvard machine: read with lpm). */
#define HIL_PROTO_ROM         PROGMEM
#define HIL_PROTO_ROM_WORD(p) pgm_read_word(p)
#define HIL_PROTO_NOINLINE    __attribute__((noinline))
#else
#define HIL_PROTO_ROM
#define HIL_PROTO_ROM_WORD(p) (*(p))
#define HIL_PROTO_NOINLINE
#endif

/* The float fields are sent as IEEE-754 binary32; avr-gcc's float (and double) is that. */
typedef char hil_proto_float_is_32_bits[(sizeof(float) == 4) ? 1 : -1];

/* ---- CRC ---------------------------------------------------------------------------- */

/* One bit of the CRC register, MSB first (polynomial 0x1021). */
#define CRC_BIT(c) (((((c) << 1) & 0xFFFFu) ^ ((((c) >> 15) & 1u) * 0x1021u)))
#define CRC_BYTE(i) \
	CRC_BIT(CRC_BIT(CRC_BIT(CRC_BIT(CRC_BIT(CRC_BIT(CRC_BIT(CRC_BIT((unsigned)(i) << 8))))))))
#define CRC_ROW4(i)  CRC_BYTE(i), CRC_BYTE((i) + 1), CRC_BYTE((i) + 2), CRC_BYTE((i) + 3)
#define CRC_ROW16(i) CRC_ROW4(i), CRC_ROW4((i) + 4), CRC_ROW4((i) + 8), CRC_ROW4((i) + 12)
#define CRC_ROW64(i) CRC_ROW16(i), CRC_ROW16((i) + 16), CRC_ROW16((i) + 32), CRC_ROW16((i) + 48)

/* The CRC register after 8 bit steps from (i << 8), for each byte value i: computed by the
 * compiler from CRC_BIT, the one definition of the step. A byte then costs one lookup: 24-26
 * cycles on the AVR in hil_proto_crc16's loop, where avr-libc's _crc_xmodem_update alone is
 * 26 instructions; each frame's CRC, received and sent, is on the round trip's critical path.
 * 512 bytes of flash (PROGMEM: not copied to RAM). */
static const uint16_t crc_table[256] HIL_PROTO_ROM = {CRC_ROW64(0), CRC_ROW64(64), CRC_ROW64(128),
                                                      CRC_ROW64(192)};

static inline uint16_t crc_step(uint16_t crc, uint8_t byte)
{
	const uint16_t t = HIL_PROTO_ROM_WORD(&crc_table[(uint8_t)(crc >> 8) ^ byte]);
	return (uint16_t)((uint16_t)(crc << 8) ^ t);
}

uint16_t hil_proto_crc16(uint16_t crc, const uint8_t *data, size_t len)
{
	const uint8_t *const end = data + len;
	while (data != end)
		crc = crc_step(crc, *data++);
	return crc;
}

/* ---- COBS --------------------------------------------------------------------------- */

/* Canonical COBS, block by block: a block is a code byte (1 + its data bytes) and up to
 * 254 non-zero data bytes. A block shorter than 254 stands for its data and the zero after
 * it (the last one for the data alone); a full one for its data alone, and it ends the
 * output only if the input ends with it (no extra 0x01). */
void hil_proto_cobs_begin(hil_proto_cobs_t *c, const uint8_t *src, size_t n)
{
	c->p = src;
	c->end = src + n;
	c->left = 0;
	c->skip_zero = 0;
	c->done = 0;
}

/* A block's code byte, or the end (hil_proto_cobs_next gives its data bytes). */
int hil_proto_cobs_next_block(hil_proto_cobs_t *c)
{
	const uint8_t *q;
	uint8_t run = 0;

	if (c->done)
		return -1;
	if (c->skip_zero)
		c->p++;
	/* The next block: the non-zero bytes from here, at most 254. */
	for (q = c->p; q < c->end && *q != 0 && run < 0xFEu; q++)
		run++;
	c->left = run;
	c->skip_zero = (uint8_t)(run < 0xFEu && q < c->end); /* *q is the zero it stands for */
	c->done = (uint8_t)(q == c->end);
	return run + 1;
}

size_t hil_proto_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap)
{
	hil_proto_cobs_t c;
	size_t out = 0;
	int b;

	hil_proto_cobs_begin(&c, src, n);
	while ((b = hil_proto_cobs_next(&c)) >= 0) {
		if (out >= cap)
			return 0;
		dst[out++] = (uint8_t)b;
	}
	return out;
}

/* ---- little-endian fields ----------------------------------------------------------- */

/* Inlined, and on a little-endian machine (the AVR, x86, ARM) a field's bytes in memory
 * order (memcpy: plain loads and stores): a call and shifts per field made packing and
 * unpacking a SENSOR or ACTUATE take ~40 us on the AVR, on the round trip's critical path. */
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define LE_NATIVE 1
#else
#define LE_NATIVE 0
#endif

static HIL_PROTO_INLINE void put_u16(uint8_t *p, uint16_t v)
{
	if (LE_NATIVE) {
		memcpy(p, &v, sizeof v);
		return;
	}
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
}

static HIL_PROTO_INLINE void put_u32(uint8_t *p, uint32_t v)
{
	if (LE_NATIVE) {
		memcpy(p, &v, sizeof v);
		return;
	}
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
	p[2] = (uint8_t)(v >> 16);
	p[3] = (uint8_t)(v >> 24);
}

static HIL_PROTO_INLINE void put_f32(uint8_t *p, float f)
{
	uint32_t v;
	memcpy(&v, &f, sizeof v);
	put_u32(p, v);
}

static HIL_PROTO_INLINE uint16_t get_u16(const uint8_t *p)
{
	uint16_t v;
	if (LE_NATIVE) {
		memcpy(&v, p, sizeof v);
		return v;
	}
	return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static HIL_PROTO_INLINE uint32_t get_u32(const uint8_t *p)
{
	uint32_t v;
	if (LE_NATIVE) {
		memcpy(&v, p, sizeof v);
		return v;
	}
	return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's complement on every target we build for (conversion is implementation-defined in
 * C99, modulo 2^N in gcc and clang). */
static HIL_PROTO_INLINE int16_t get_i16(const uint8_t *p)
{
	return (int16_t)get_u16(p);
}

static HIL_PROTO_INLINE int32_t get_i32(const uint8_t *p)
{
	return (int32_t)get_u32(p);
}

static HIL_PROTO_INLINE float get_f32(const uint8_t *p)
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

size_t hil_proto_raw_frame(const hil_proto_msg_t *msg, uint8_t raw[HIL_PROTO_MAX_RAW])
{
	int plen = hil_proto_payload_len(msg->type);
	size_t n;

	if (plen < 0)
		return 0;
	raw[0] = msg->type;
	put_u16(raw + 1, msg->seq);
	pack_payload(msg, raw + HIL_PROTO_HEADER_LEN);
	n = HIL_PROTO_HEADER_LEN + (size_t)plen;
	put_u16(raw + n, hil_proto_crc16(HIL_PROTO_CRC_INIT, raw, n));
	return n + HIL_PROTO_CRC_LEN;
}

size_t hil_proto_encode(const hil_proto_msg_t *msg, uint8_t *out, size_t cap)
{
	uint8_t raw[HIL_PROTO_MAX_RAW];
	size_t n = hil_proto_raw_frame(msg, raw);
	size_t enc;

	if (n == 0 || cap < 1)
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

static inline void append(hil_proto_decoder_t *d, uint8_t v)
{
	const uint8_t n = d->len;
	/* Cannot overflow: each COBS byte yields at most one decoded byte and the first yields
	 * none, so len < enc_len <= HIL_PROTO_MAX_ENC = sizeof buf + 1. Checked all the same. */
	if (n < sizeof d->buf) {
		d->buf[n] = v;
		d->len = (uint8_t)(n + 1u);
	}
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

/* The delimiter and an oversize frame are kept out of hil_proto_decoder_push's own code:
 * on the AVR its per-byte path then needs no registers saved (at 2 Mbaud a byte lasts 80
 * cycles, and the firmware decodes each as it comes). */
static HIL_PROTO_NOINLINE hil_proto_result_t end_frame(hil_proto_decoder_t *d, hil_proto_msg_t *msg)
{
	hil_proto_result_t r;

	if (d->discard || d->enc_len == 0)
		r = HIL_PROTO_NONE; /* oversize was counted already; or an idle delimiter */
	else if (d->left != 0)
		r = HIL_PROTO_E_FRAMING; /* the last COBS block was cut short */
	else
		r = finish(d, msg);
	start_frame(d);
	return count(d, r);
}

static HIL_PROTO_NOINLINE hil_proto_result_t oversize(hil_proto_decoder_t *d)
{
	d->discard = 1;
	return count(d, HIL_PROTO_E_OVERSIZE);
}

hil_proto_result_t hil_proto_decoder_push(hil_proto_decoder_t *d, uint8_t byte,
                                          hil_proto_msg_t *msg)
{
	const uint8_t enc_len = d->enc_len;
	const uint8_t left = d->left;

	if (byte == 0) /* delimiter: the frame in progress ends here */
		return end_frame(d, msg);
	if (d->discard)
		return HIL_PROTO_NONE;
	if (enc_len >= HIL_PROTO_MAX_ENC)
		return oversize(d);
	d->enc_len = (uint8_t)(enc_len + 1u);
	if (left != 0) { /* a data byte */
		d->left = (uint8_t)(left - 1u);
	} else { /* a code byte starts the next block */
		const uint8_t code = d->code;
		d->code = byte;
		d->left = (uint8_t)(byte - 1u);
		if (code == 0 || code == 0xFFu)
			return HIL_PROTO_NONE; /* the first block, or one after a full one: no zero */
		byte = 0;                  /* the zero that ended the previous block */
	}
	append(d, byte);
	return HIL_PROTO_NONE;
}

void hil_proto_abi(hil_proto_abi_t *abi)
{
	abi->msg = (uint16_t)sizeof(hil_proto_msg_t);
	abi->decoder = (uint16_t)sizeof(hil_proto_decoder_t);
	abi->off_u = (uint16_t)offsetof(hil_proto_msg_t, u);
}
