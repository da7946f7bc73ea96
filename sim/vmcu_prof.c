/*
 * vmcu_prof.c: the cycle profile (--profile FILE).
 *
 * The firmware marks where each stage of its control step starts by writing the stage's
 * number (1-15) to GPIOR0, and 0 where the step ends (firmware/avr/hil_mark.h: ldi + out,
 * 2 cycles). A write callback on GPIOR0 reads the cycle counter at each mark; the cycles from
 * one mark to the next belong to the stage the first one opened. A step runs from a nonzero
 * mark after a 0 to the next 0, and is one line of FILE:
 *
 *   START TOTAL STAGE:CYCLES ...
 *
 * START is the cycle of its first mark, TOTAL the cycles from there to its closing 0, then
 * the cycles of each stage that ran, in stage order (a stage marked twice in a step adds
 * up). Interrupts that come in a stage count in it, as they do in the firmware's own Timer1
 * count. At exit comment lines (#) give each stage's steps, mean, min and max. A reset
 * drops the step under way. Without --profile nothing is registered and GPIOR0 is a plain
 * register.
 */
#include <errno.h>
#include <inttypes.h>
#include <stdio.h>
#include <string.h>

#include "sim_avr.h"
#include "sim_io.h"

#include "vmcu.h"
#include "vmcu_prof.h"

/* GPIOR0's data address on the ATmega48/88/168/328 (and 640/1280/2560) */
#define PROF_REG    0x3e
#define PROF_STAGES 16 /* stage numbers 1-15; 0 ends the step */

typedef struct {
	uint64_t steps, sum, min, max;
} stat_t;

static FILE *out;
static avr_io_t io; /* its reset hook drops the step under way */
static int open_step, stage;
static avr_cycle_count_t step_start, mark;
static uint64_t cycles[PROF_STAGES]; /* of the step under way */
static stat_t stats[PROF_STAGES], totals;
static uint64_t ignored; /* writes of a number above 15 */

static void add(stat_t *s, uint64_t v)
{
	if (!s->steps || v < s->min)
		s->min = v;
	if (v > s->max)
		s->max = v;
	s->sum += v;
	s->steps++;
}

static void end_step(avr_cycle_count_t now)
{
	const uint64_t total = now - step_start;
	fprintf(out, "%" PRIu64 " %" PRIu64, (uint64_t)step_start, total);
	for (int i = 1; i < PROF_STAGES; i++) {
		if (!cycles[i])
			continue;
		fprintf(out, " %d:%" PRIu64, i, cycles[i]);
		add(&stats[i], cycles[i]);
	}
	fputc('\n', out);
	add(&totals, total);
	open_step = 0;
}

/* The hot path: a few additions per mark, one line of output per step. */
static void on_mark(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)param;
	avr->data[addr] = v; /* it stays a register the firmware can read back */
	const avr_cycle_count_t now = avr->cycle;
	if (v >= PROF_STAGES) {
		ignored++;
		return;
	}
	if (open_step)
		cycles[stage] += now - mark;
	else if (v) {
		open_step = 1;
		step_start = now;
		memset(cycles, 0, sizeof(cycles));
	}
	mark = now;
	stage = v;
	if (open_step && !v)
		end_step(now);
}

static void prof_reset(avr_io_t *port)
{
	(void)port;
	open_step = 0;
	stage = 0;
}

void setup_profile(void)
{
	if (!g.profile_path)
		return;
	out = fopen(g.profile_path, "w");
	if (!out)
		die(EXIT_USAGE, "cannot write the profile %s: %s", g.profile_path, strerror(errno));
	fputs("# hil-vmcu cycle profile: one control step a line, from its first write to GPIOR0\n"
	      "# to the write of 0: start cycle, total cycles, then stage:cycles\n",
	      out);
	io = (avr_io_t){.kind = "hil-prof", .reset = prof_reset};
	avr_register_io(g.avr, &io);
	avr_register_io_write(g.avr, PROF_REG, on_mark, NULL);
}

static void summary_line(const char *name, const stat_t *s)
{
	fprintf(out, "# %-5s %8" PRIu64 " %10.1f %8" PRIu64 " %8" PRIu64 "\n", name, s->steps,
	        (double)s->sum / (double)s->steps, s->min, s->max);
}

void close_profile(void)
{
	if (!out)
		return;
	fprintf(out, "# %" PRIu64 " steps%s\n# stage    steps       mean      min      max\n",
	        totals.steps, open_step ? " (and one cut off by the exit)" : "");
	for (int i = 1; i < PROF_STAGES; i++) {
		if (!stats[i].steps)
			continue;
		char name[8];
		snprintf(name, sizeof(name), "%d", i);
		summary_line(name, &stats[i]);
	}
	if (totals.steps)
		summary_line("total", &totals);
	if (ignored)
		fprintf(out, "# %" PRIu64 " writes of a stage number above 15 ignored\n", ignored);
	if (fclose(out) != 0)
		msg("warning: cannot write the profile %s: %s", g.profile_path, strerror(errno));
	else
		msg("profile of %" PRIu64 " steps written to %s", totals.steps, g.profile_path);
	out = NULL;
}
