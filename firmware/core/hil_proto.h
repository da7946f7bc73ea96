/*
 * hil_proto.h - the bench <-> MCU wire protocol (docs/protocol.md is the spec).
 *
 * A frame on the wire is COBS(raw) followed by one 0x00 delimiter, where
 *   raw = type u8 | seq u16 | payload | CRC-16/CCITT-FALSE u16 (over type..payload)
 * and every multi-byte field is little-endian. The Python side (hil_bench/link/) implements
 * the same spec; hil_bench/link/frames.json holds golden frames that both must reproduce.
 *
 * Portable C99 for the host and the ATmega328P: no AVR headers, no malloc, no stdio, fixed
 * buffers (the decoder is 80-odd bytes of RAM), every length bounded.
 */
#ifndef HIL_PROTO_H
#define HIL_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The protocol version, HIL_PROTO_MAX_PAYLOAD, the type codes (HIL_PROTO_SENSOR, ...),
 * payload lengths (HIL_PROTO_SENSOR_LEN, ...), STATUS error codes (HIL_PROTO_ERR_*) and the
 * message structs, hil_proto_msg_t among them: generated from the message table
 * hil_bench/link/messages.py (docs/protocol.md, section 3). ACTUATE.flags and STATUS.flags
 * carry the core's HIL_FLAG_* bits (hil_core.h); duties are the core's Q15 values
 * (HIL_DUTY_FULL_SCALE). */
#include "hil_proto_msgs_gen.h"

/* Frame sizes (bytes). COBS adds one byte per started 254 bytes, so one for any raw frame
 * we allow; the delimiter adds one more. */
#define HIL_PROTO_HEADER_LEN 3u /* type, seq */
#define HIL_PROTO_CRC_LEN    2u
#define HIL_PROTO_MIN_RAW    (HIL_PROTO_HEADER_LEN + HIL_PROTO_CRC_LEN)  /* 5 */
#define HIL_PROTO_MAX_RAW    (HIL_PROTO_MIN_RAW + HIL_PROTO_MAX_PAYLOAD) /* 61 */
#define HIL_PROTO_MAX_ENC    (HIL_PROTO_MAX_RAW + 1u) /* 62: COBS bytes between delimiters */
#define HIL_PROTO_MAX_WIRE   (HIL_PROTO_MAX_ENC + 1u) /* 63: with the delimiter */

/* What one decoder step produced. */
typedef enum {
	HIL_PROTO_NONE = 0,       /* nothing yet: feed more bytes */
	HIL_PROTO_OK = 1,         /* a valid frame is in *msg */
	HIL_PROTO_E_CRC = 2,      /* CRC mismatch */
	HIL_PROTO_E_FRAMING = 3,  /* bad COBS, too short, wrong payload length for its type */
	HIL_PROTO_E_OVERSIZE = 4, /* more than HIL_PROTO_MAX_ENC bytes without a delimiter */
	HIL_PROTO_E_UNKNOWN = 5   /* valid CRC, unknown type (a newer peer?) */
} hil_proto_result_t;

/* Streaming decoder state. Zero-initialised (or hil_proto_decoder_init) = idle. */
typedef struct {
	/* The small fields first: the AVR reaches 63 bytes into a struct in one instruction. */
	uint8_t len;     /* bytes in buf */
	uint8_t enc_len; /* COBS bytes since the last delimiter */
	uint8_t left;    /* data bytes left in the current COBS block */
	uint8_t code;    /* current block's code byte, 0 before the first */
	uint8_t discard; /* oversize: drop bytes until the next delimiter */
	hil_proto_counters_t count;
	uint8_t buf[HIL_PROTO_MAX_RAW]; /* decoded bytes of the frame in progress */
} hil_proto_decoder_t;

/* In the middle of a frame: bytes have come since the last delimiter. */
static inline int hil_proto_decoder_in_frame(const hil_proto_decoder_t *d)
{
	return d->enc_len != 0 || d->discard != 0;
}

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.
 * hil_proto_crc16(HIL_PROTO_CRC_INIT, "123456789", 9) == 0x29B1. */
#define HIL_PROTO_CRC_INIT 0xFFFFu
uint16_t hil_proto_crc16(uint16_t crc, const uint8_t *data, size_t len);

/* COBS-encode n bytes into dst (no delimiter). Returns the encoded length, 0 if it would
 * not fit in cap. Needs cap >= n + n / 254 + 1. */
size_t hil_proto_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap);

/* The same encoding one output byte at a time, in order, so that a sender can put each byte
 * on the wire as soon as it is known instead of after the whole frame (the firmware does).
 * src must stay unchanged until the end. */
typedef struct {
	const uint8_t *p;   /* the next source byte */
	const uint8_t *end; /* one past the last source byte */
	uint8_t left;       /* data bytes of the current block still to give */
	uint8_t skip_zero;  /* the current block ends at a zero: skip it before the next block */
	uint8_t done;       /* the current block is the last */
} hil_proto_cobs_t;
void hil_proto_cobs_begin(hil_proto_cobs_t *c, const uint8_t *src, size_t n);
/* The next encoded byte (1..255), or -1 after the last. */
int hil_proto_cobs_next_block(hil_proto_cobs_t *c);
static inline int hil_proto_cobs_next(hil_proto_cobs_t *c)
{
	/* A data byte of the current block, the common case, inline: on the AVR a call costs
	 * as much again, and at 2 Mbaud a byte lasts 80 cycles. */
	if (c->left != 0) {
		c->left--;
		return *c->p++;
	}
	return hil_proto_cobs_next_block(c);
}

/* Payload length of a known type, or -1. */
int hil_proto_payload_len(uint8_t type);

/* Encode msg as a complete wire frame (COBS + 0x00) into out. Returns the number of bytes
 * (at most HIL_PROTO_MAX_WIRE), 0 for an unknown type or if cap is too small. */
size_t hil_proto_encode(const hil_proto_msg_t *msg, uint8_t *out, size_t cap);

/* The raw frame of msg (type, seq, payload, CRC: what hil_proto_encode COBS-encodes) into
 * raw. Returns its length (at most HIL_PROTO_MAX_RAW), 0 for an unknown type. */
size_t hil_proto_raw_frame(const hil_proto_msg_t *msg, uint8_t raw[HIL_PROTO_MAX_RAW]);

void hil_proto_decoder_init(hil_proto_decoder_t *d);

/* Feed one received byte. On HIL_PROTO_OK the frame is in *msg (otherwise *msg is left
 * unchanged); every other result except NONE has been counted in d->count. Resyncs at the
 * next 0x00 after any error. Empty frames (0x00 0x00) are ignored: idle delimiters. */
hil_proto_result_t hil_proto_decoder_push(hil_proto_decoder_t *d, uint8_t byte,
                                          hil_proto_msg_t *msg);

/* Sizes of the public structs, for the Python ctypes mirror's layout check. */
typedef struct {
	uint16_t msg;
	uint16_t decoder;
	uint16_t off_u; /* offset of msg.u */
} hil_proto_abi_t;
void hil_proto_abi(hil_proto_abi_t *abi);

#ifdef __cplusplus
}
#endif
#endif /* HIL_PROTO_H */
