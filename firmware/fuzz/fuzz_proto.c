/*
 * fuzz_proto.c - fuzz target for the protocol decoder (libFuzzer entry point; the
 * standalone driver in fuzz_main.c calls the same function when clang is not available).
 *
 * Built with AddressSanitizer + UndefinedBehaviorSanitizer, so any out-of-bounds access or
 * UB aborts. On top of that it checks the decoder's contract and aborts on a violation:
 *   1. whatever bytes arrive, every result other than NONE is counted exactly once;
 *   2. every frame it accepts re-encodes and decodes to the same bytes;
 *   3. after any garbage, a delimiter followed by a valid frame is always recovered, and
 *      the frame (built from the input's first bytes, any field values) round-trips.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/hil_proto.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
uint8_t fuzz_known_type(uint32_t pick);

static void fail(const char *what)
{
	fprintf(stderr, "fuzz_proto: contract violated: %s\n", what);
	abort();
}

static uint32_t total(const hil_proto_counters_t *c)
{
	return c->frames_ok + c->crc_errors + c->framing_errors + c->unknown_types;
}

/* Decode a complete wire frame with a fresh decoder; expect exactly one OK at the end. */
static void expect_frame(const uint8_t *wire, size_t n, hil_proto_msg_t *out)
{
	hil_proto_decoder_t d;
	size_t i;
	hil_proto_decoder_init(&d);
	for (i = 0; i < n; i++) {
		hil_proto_result_t r = hil_proto_decoder_push(&d, wire[i], out);
		if (r != (i + 1 == n ? HIL_PROTO_OK : HIL_PROTO_NONE))
			fail("encoded frame did not decode");
	}
}

/* The frame must survive encode -> decode -> encode unchanged. */
static void check_roundtrip(const hil_proto_msg_t *m)
{
	uint8_t a[HIL_PROTO_MAX_WIRE], b[HIL_PROTO_MAX_WIRE];
	hil_proto_msg_t back;
	size_t na = hil_proto_encode(m, a, sizeof a), nb;
	if (na == 0 || na > HIL_PROTO_MAX_WIRE)
		fail("valid message did not encode");
	memset(&back, 0, sizeof back);
	expect_frame(a, na, &back);
	if (back.type != m->type || back.seq != m->seq)
		fail("header changed in round trip");
	nb = hil_proto_encode(&back, b, sizeof b);
	if (nb != na || memcmp(a, b, na) != 0)
		fail("payload changed in round trip");
}

/* One of the known types (pick modulo their number), found through hil_proto_payload_len()
 * so that no list of them is kept here: a type added to the message table is fuzzed too. */
uint8_t fuzz_known_type(uint32_t pick)
{
	static uint8_t types[256];
	static unsigned n;
	unsigned t;

	if (n == 0) {
		for (t = 0; t < 256u; t++)
			if (hil_proto_payload_len((uint8_t)t) >= 0)
				types[n++] = (uint8_t)t;
	}
	return types[pick % n];
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	hil_proto_decoder_t d;
	hil_proto_msg_t m, probe;
	uint32_t events = 0;
	uint8_t wire[HIL_PROTO_MAX_WIRE];
	size_t i, n, take;

	/* 1 + 2: the input as a byte stream. */
	hil_proto_decoder_init(&d);
	for (i = 0; i < size; i++) {
		hil_proto_result_t r = hil_proto_decoder_push(&d, data[i], &m);
		if (r != HIL_PROTO_NONE)
			events++;
		if (r == HIL_PROTO_OK)
			check_roundtrip(&m);
		if (d.len > sizeof d.buf || d.enc_len > HIL_PROTO_MAX_ENC)
			fail("decoder state out of bounds");
	}
	if (total(&d.count) != events)
		fail("an error was not counted, or counted twice");

	/* 3: resync. A message with fields taken from the input, any values. */
	memset(&probe, 0, sizeof probe);
	probe.type = fuzz_known_type(size ? data[0] : 0u);
	probe.seq = (uint16_t)(size > 2 ? (data[1] | (data[2] << 8)) : 0);
	take = size < sizeof probe.u ? size : sizeof probe.u;
	memcpy(&probe.u, data, take);
	n = hil_proto_encode(&probe, wire, sizeof wire);
	if (n == 0)
		fail("probe did not encode");
	hil_proto_decoder_push(&d, 0, &m); /* may end a garbage frame: any result */
	for (i = 0; i < n; i++) {
		hil_proto_result_t r = hil_proto_decoder_push(&d, wire[i], &m);
		if (r != (i + 1 == n ? HIL_PROTO_OK : HIL_PROTO_NONE))
			fail("no resync at the delimiter");
	}
	check_roundtrip(&m);
	return 0;
}
