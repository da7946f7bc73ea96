/*
 * fuzz_main.c - standalone driver for fuzz_proto.c when libFuzzer is not available (gcc
 * with ASan+UBSan). Feeds random streams for FUZZ_SECONDS: pure noise, noise with zeros,
 * and valid frames spliced into noise with a few bytes flipped.
 *
 *   fuzz_proto_standalone SECONDS [SEED]
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "../core/hil_proto.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
uint8_t fuzz_known_type(uint32_t pick); /* fuzz_proto.c */

static uint64_t rng_state;

static uint32_t rnd(void) /* xorshift64*: fast, seeded, good enough for test streams */
{
	rng_state ^= rng_state >> 12;
	rng_state ^= rng_state << 25;
	rng_state ^= rng_state >> 27;
	return (uint32_t)((rng_state * 0x2545F4914F6CDD1Dull) >> 32);
}

static size_t make_input(uint8_t *buf, size_t cap)
{
	size_t n = 0, target = rnd() % cap;
	unsigned style = rnd() % 3u;
	while (n < target) {
		if (style == 2 && rnd() % 4u == 0) { /* a valid frame, maybe damaged */
			uint8_t wire[HIL_PROTO_MAX_WIRE];
			hil_proto_msg_t m;
			size_t k, len;
			for (k = 0; k < sizeof m; k++)
				((uint8_t *)&m)[k] = (uint8_t)rnd();
			m.type = fuzz_known_type(rnd());
			len = hil_proto_encode(&m, wire, sizeof wire);
			if (rnd() % 2u)
				wire[rnd() % len] ^= (uint8_t)(1u << (rnd() % 8u));
			for (k = 0; k < len && n < cap; k++)
				buf[n++] = wire[k];
		} else if (style == 0) {
			buf[n++] = (uint8_t)rnd();
		} else { /* noise with frequent delimiters and small COBS codes */
			uint32_t r = rnd();
			buf[n++] = (r % 8u == 0) ? 0 : (uint8_t)((r >> 8) % 32u);
		}
	}
	return n;
}

int main(int argc, char **argv)
{
	static uint8_t buf[512];
	double seconds = argc > 1 ? atof(argv[1]) : 10.0;
	unsigned long long runs = 0;
	time_t start = time(NULL);

	rng_state = argc > 2 ? strtoull(argv[2], NULL, 10) : (uint64_t)start;
	if (rng_state == 0)
		rng_state = 1;
	do {
		int k;
		for (k = 0; k < 1000; k++, runs++) {
			size_t n = make_input(buf, sizeof buf);
			LLVMFuzzerTestOneInput(buf, n);
		}
	} while (difftime(time(NULL), start) < seconds);
	printf("Done %llu runs in %.0f second(s) (standalone driver), no finding\n", runs,
	       difftime(time(NULL), start));
	return 0;
}
