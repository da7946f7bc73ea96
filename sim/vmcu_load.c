/*
 * vmcu_load.c: the AVR and its flash.
 *
 * An ELF is checked before simavr reads it (is it an AVR's? built for this MCU and this
 * clock?), and its code must fit in the flash. A bootloader comes as Intel HEX, read here
 * rather than by simavr, and runs from its base address as with BOOTRST programmed. On
 * exit the flash can be written back as Intel HEX (what a bootloader wrote into it).
 */
#include <errno.h>
#include <inttypes.h>
#include <stdio.h>
#include <string.h>
#include <sys/stat.h>

#include "sim_avr.h"
#include "sim_elf.h"

#include "vmcu.h"
#include "vmcu_load.h"
#include "vmcu_log.h"

static const struct {
	const char *mcu;
	int arch;
} mcu_arch[] = {
	{"atmega328p", 5},  {"atmega328", 5},   {"atmega168p", 5}, {"atmega168", 5},
	{"atmega32", 5},    {"atmega16", 5},    {"atmega644p", 5}, {"atmega644", 5},
	{"atmega324p", 5},  {"atmega164p", 5},  {"atmega32u4", 5}, {"atmega169p", 5},
	{"atmega88", 4},    {"atmega88p", 4},   {"atmega48", 4},   {"atmega8", 4},
	{"atmega1280", 51}, {"atmega1281", 51}, {"atmega128", 51}, {"atmega1284p", 51},
	{"atmega2560", 6},  {"atmega2561", 6},  {"attiny85", 25},  {"attiny45", 25},
	{"attiny25", 25},   {"attiny84", 25},   {"attiny44", 25},  {"attiny2313", 25},
	{"attiny13", 25},
};

static int arch_of_mcu(const char *mcu)
{
	for (size_t i = 0; i < sizeof(mcu_arch) / sizeof(mcu_arch[0]); i++)
		if (strcmp(mcu_arch[i].mcu, mcu) == 0)
			return mcu_arch[i].arch;
	return -1;
}

/* Checks the ELF header; returns the AVR architecture number from e_flags. */
static int check_elf_header(const char *path)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		die(EXIT_USAGE, "cannot open ELF %s: %s", path, strerror(errno));
	uint8_t h[52];
	size_t n = fread(h, 1, sizeof(h), f);
	fclose(f);
	if (n < sizeof(h) || memcmp(h, "\177ELF", 4) != 0)
		die(EXIT_USAGE, "%s is not an ELF file", path);
	if (h[4] != 1 || h[5] != 1)
		die(EXIT_USAGE, "%s is not a 32-bit little-endian ELF (not built for an AVR)", path);
	unsigned machine = (unsigned)h[18] | ((unsigned)h[19] << 8);
	if (machine != 83) /* EM_AVR */
		die(EXIT_USAGE, "%s is not built for an AVR (ELF machine %u)", path, machine);
	uint32_t flags = (uint32_t)h[36] | ((uint32_t)h[37] << 8) | ((uint32_t)h[38] << 16) |
	                 ((uint32_t)h[39] << 24);
	return (int)(flags & 0x7f);
}

static elf_firmware_t fw; /* large: keep it off the stack */

static void load_elf(const struct vmcu_opts *o, struct vmcu_board *b)
{
	struct stat st;
	if (stat(o->elf, &st) != 0)
		die(EXIT_USAGE, "ELF not found: %s", o->elf);
	int arch = check_elf_header(o->elf);
	memset(&fw, 0, sizeof(fw));
	if (elf_read_firmware(o->elf, &fw) != 0)
		die(EXIT_USAGE, "cannot load ELF %s", o->elf);
	if (fw.mmcu[0] && b->mcu && strcmp(fw.mmcu, b->mcu) != 0)
		die(EXIT_USAGE, "%s is built for %s, not for %s", o->elf, fw.mmcu, b->mcu);
	if (!fw.mmcu[0]) {
		if (!b->mcu)
			die(EXIT_USAGE, "%s has no .mmcu section naming its MCU: give --mcu", o->elf);
		int want = arch_of_mcu(b->mcu);
		if (want >= 0 && arch != want)
			die(EXIT_USAGE, "%s is built for AVR architecture avr%d, not for %s (avr%d)", o->elf,
			    arch, b->mcu, want);
		snprintf(fw.mmcu, sizeof(fw.mmcu), "%s", b->mcu);
	}
	if (fw.frequency && b->freq && fw.frequency != b->freq)
		die(EXIT_USAGE, "%s is built for %" PRIu32 " Hz, not for %" PRIu32 " Hz", o->elf,
		    fw.frequency, b->freq);
	if (!fw.frequency) {
		if (!b->freq)
			die(EXIT_USAGE, "%s has no .mmcu section giving its clock: give --freq", o->elf);
		fw.frequency = b->freq;
	}
	b->mcu = fw.mmcu;
	b->freq = fw.frequency;
}

static void check_elf_fits(const char *elf, const struct vmcu_board *b)
{
	if ((uint64_t)fw.flashbase + fw.flashsize > (uint64_t)b->avr->flashend + 1)
		die(EXIT_USAGE,
		    "%s has %" PRIu32 " bytes of code, more than the %" PRIu32 " bytes of flash of the %s",
		    elf, fw.flashsize, b->avr->flashend + 1, b->mcu);
}

static void make_avr(const struct vmcu_opts *o, struct vmcu_board *b)
{
	b->avr = avr_make_mcu_by_name(b->mcu);
	if (!b->avr)
		die(EXIT_USAGE, "simavr does not know the MCU '%s'", b->mcu);
	avr_init(b->avr);
	b->avr->log = (uint8_t)(o->verbose ? LOG_TRACE : LOG_ERROR);
	b->avr->frequency = b->freq;
}

static int hexval(const char *p, int n)
{
	int v = 0;
	for (int i = 0; i < n; i++) {
		char c = p[i];
		int d = c >= '0' && c <= '9'   ? c - '0'
		        : c >= 'A' && c <= 'F' ? c - 'A' + 10
		        : c >= 'a' && c <= 'f' ? c - 'a' + 10
		                               : -1;
		if (d < 0)
			return -1;
		v = v * 16 + d;
	}
	return v;
}

/* Intel HEX into flash (simavr's reader rejects the type 03 records Arduino's bootloaders
 * carry). Returns the lowest address written. */
static uint32_t load_ihex(const struct vmcu_board *b, const char *path)
{
	FILE *f = fopen(path, "r");
	if (!f)
		die(EXIT_USAGE, "cannot open %s: %s", path, strerror(errno));
	char line[600];
	uint32_t upper = 0, lowest = UINT32_MAX, lineno = 0;
	int done = 0;
	while (!done && fgets(line, sizeof(line), f)) {
		lineno++;
		size_t len = strcspn(line, "\r\n");
		if (len == 0)
			continue;
		int count = len >= 11 && line[0] == ':' ? hexval(line + 1, 2) : -1;
		if (count < 0 || len != (size_t)(11 + 2 * count))
			die(EXIT_USAGE, "%s:%" PRIu32 ": not an Intel HEX record", path, lineno);
		uint8_t rec[5 + 255];
		uint8_t sum = 0;
		for (int i = 0; i < 5 + count; i++) {
			int x = hexval(line + 1 + 2 * i, 2);
			if (x < 0)
				die(EXIT_USAGE, "%s:%" PRIu32 ": not an Intel HEX record", path, lineno);
			rec[i] = (uint8_t)x;
			sum = (uint8_t)(sum + x);
		}
		if (sum != 0)
			die(EXIT_USAGE, "%s:%" PRIu32 ": bad checksum", path, lineno);
		uint32_t addr = ((uint32_t)rec[1] << 8) | rec[2];
		switch (rec[3]) {
		case 0x00: {
			uint32_t a = upper + addr;
			if ((uint64_t)a + (uint32_t)count > (uint64_t)b->avr->flashend + 1)
				die(EXIT_USAGE, "%s does not fit in the flash of the %s", path, b->mcu);
			memcpy(b->avr->flash + a, rec + 4, (size_t)count);
			if (count && a < lowest)
				lowest = a;
			break;
		}
		case 0x01: done = 1; break;
		case 0x02: upper = (((uint32_t)rec[4] << 8) | rec[5]) << 4; break;
		case 0x04: upper = (((uint32_t)rec[4] << 8) | rec[5]) << 16; break;
		default: break; /* 03, 05: start address, meaningless on an AVR */
		}
	}
	fclose(f);
	if (lowest == UINT32_MAX)
		die(EXIT_USAGE, "%s holds no data", path);
	return lowest;
}

static void load_bootloader(const char *path, struct vmcu_board *b)
{
	struct stat st;
	if (stat(path, &st) != 0)
		die(EXIT_USAGE, "bootloader HEX not found: %s", path);
	uint32_t base = load_ihex(b, path);
	if (base == 0)
		die(EXIT_USAGE, "%s does not look like a bootloader (it starts at 0)", path);
	/* BOOTRST programmed: the reset vector is the bootloader's start */
	b->boot_base = base;
	b->avr->reset_pc = base;
	b->avr->pc = base;
	b->avr->codeend = b->avr->flashend;
}

void write_flash_hex(const avr_t *avr, const char *path)
{
	FILE *f = fopen(path, "w");
	if (!f) {
		msg("warning: cannot write %s: %s", path, strerror(errno));
		return;
	}
	uint32_t size = avr->flashend + 1, upper = 0;
	for (uint32_t a = 0; a < size; a += 16) {
		uint32_t len = size - a < 16 ? size - a : 16;
		int used = 0;
		for (uint32_t i = 0; i < len; i++)
			used |= avr->flash[a + i] != 0xff;
		if (!used)
			continue;
		if ((a >> 16) != upper) {
			upper = a >> 16;
			uint8_t sum = (uint8_t)(0x02 + 0x04 + (upper >> 8) + (upper & 0xff));
			fprintf(f, ":02000004%04X%02X\n", upper, (uint8_t)(0x100 - sum));
		}
		uint8_t sum = (uint8_t)(len + ((a >> 8) & 0xff) + (a & 0xff));
		fprintf(f, ":%02X%04X00", len, a & 0xffff);
		for (uint32_t i = 0; i < len; i++) {
			fprintf(f, "%02X", avr->flash[a + i]);
			sum = (uint8_t)(sum + avr->flash[a + i]);
		}
		fprintf(f, "%02X\n", (uint8_t)(0x100 - sum));
	}
	fputs(":00000001FF\n", f);
	fclose(f);
}

/* The firmware into a new AVR: the ELF (--elf), then the bootloader (--bootloader). */
void load_firmware(const struct vmcu_opts *o, struct vmcu_board *b)
{
	*b = (struct vmcu_board){.mcu = o->mcu, .freq = o->freq};
	if (o->elf)
		load_elf(o, b);
	make_avr(o, b);
	if (o->elf) {
		check_elf_fits(o->elf, b);
		avr_load_firmware(b->avr, &fw);
	}
	b->avr->frequency = b->freq;
	if (o->bootloader)
		load_bootloader(o->bootloader, b);
}
