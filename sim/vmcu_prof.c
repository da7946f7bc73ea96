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
#include <stdlib.h>
#include <string.h>

#include "sim_avr.h"
#include "sim_io.h"

#include "vmcu.h"
#include "vmcu_log.h"
#include "vmcu_prof.h"

/* GPIOR0's data address on the ATmega48/88/168/328 (and 640/1280/2560) */
#define PROF_REG    0x3e
#define PROF_STAGES 16 /* stage numbers 1-15; 0 ends the step */

typedef struct {
	uint64_t steps, sum, min, max;
} stat_t;

struct vmcu_prof {
	avr_io_t io; /* first: its reset hook drops the step under way */
	FILE *out;
	const char *path;
	int open_step, stage;
	avr_cycle_count_t step_start, mark;
	uint64_t cycles[PROF_STAGES]; /* of the step under way */
	stat_t stats[PROF_STAGES], totals;
	uint64_t ignored; /* writes of a number above 15 */
};

static void add(stat_t *s, uint64_t v)
{
	if (!s->steps || v < s->min)
		s->min = v;
	if (v > s->max)
		s->max = v;
	s->sum += v;
	s->steps++;
}

static void end_step(struct vmcu_prof *p, avr_cycle_count_t now)
{
	const uint64_t total = now - p->step_start;
	fprintf(p->out, "%" PRIu64 " %" PRIu64, (uint64_t)p->step_start, total);
	for (int i = 1; i < PROF_STAGES; i++) {
		if (!p->cycles[i])
			continue;
		fprintf(p->out, " %d:%" PRIu64, i, p->cycles[i]);
		add(&p->stats[i], p->cycles[i]);
	}
	fputc('\n', p->out);
	add(&p->totals, total);
	p->open_step = 0;
}

/* The hot path: a few additions per mark, one line of output per step. */
static void on_mark(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	struct vmcu_prof *p = param;
	avr->data[addr] = v; /* it stays a register the firmware can read back */
	const avr_cycle_count_t now = avr->cycle;
	if (v >= PROF_STAGES) {
		p->ignored++;
		return;
	}
	if (p->open_step)
		p->cycles[p->stage] += now - p->mark;
	else if (v) {
		p->open_step = 1;
		p->step_start = now;
		memset(p->cycles, 0, sizeof(p->cycles));
	}
	p->mark = now;
	p->stage = v;
	if (p->open_step && !v)
		end_step(p, now);
}

static void prof_reset(avr_io_t *port)
{
	struct vmcu_prof *p = (struct vmcu_prof *)port;
	p->open_step = 0;
	p->stage = 0;
}

struct vmcu_prof *prof_open(avr_t *avr, const char *path)
{
	if (!path)
		return NULL;
	struct vmcu_prof *p = calloc(1, sizeof(*p));
	if (!p)
		die(EXIT_RUNTIME, "out of memory");
	p->path = path;
	p->out = fopen(path, "w");
	if (!p->out)
		die(EXIT_USAGE, "cannot write the profile %s: %s", path, strerror(errno));
	fputs("# hil-vmcu cycle profile: one control step a line, from its first write to GPIOR0\n"
	      "# to the write of 0: start cycle, total cycles, then stage:cycles\n",
	      p->out);
	p->io = (avr_io_t){.kind = "hil-prof", .reset = prof_reset};
	avr_register_io(avr, &p->io);
	avr_register_io_write(avr, PROF_REG, on_mark, p);
	return p;
}

static void summary_line(FILE *out, const char *name, const stat_t *s)
{
	fprintf(out, "# %-5s %8" PRIu64 " %10.1f %8" PRIu64 " %8" PRIu64 "\n", name, s->steps,
	        (double)s->sum / (double)s->steps, s->min, s->max);
}

void prof_close(struct vmcu_prof *p)
{
	if (!p || !p->out)
		return;
	fprintf(p->out, "# %" PRIu64 " steps%s\n# stage    steps       mean      min      max\n",
	        p->totals.steps, p->open_step ? " (and one cut off by the exit)" : "");
	for (int i = 1; i < PROF_STAGES; i++) {
		if (!p->stats[i].steps)
			continue;
		char name[8];
		snprintf(name, sizeof(name), "%d", i);
		summary_line(p->out, name, &p->stats[i]);
	}
	if (p->totals.steps)
		summary_line(p->out, "total", &p->totals);
	if (p->ignored)
		fprintf(p->out, "# %" PRIu64 " writes of a stage number above 15 ignored\n", p->ignored);
	if (fclose(p->out) != 0)
		msg("warning: cannot write the profile %s: %s", p->path, strerror(errno));
	else
		msg("profile of %" PRIu64 " steps written to %s", p->totals.steps, p->path);
	p->out = NULL;
}
