/*
 * vmcu_log.c: messages on stderr, die(), simavr's log, the JSON status lines.
 */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "sim_avr.h"

#include "vmcu.h"
#include "vmcu_log.h"

static int verbose;
static int status_fd = -1;
static void (*exit_hook)(void *);
static void *exit_arg;
static char simavr_error[256];
static int crash_seen;

static const char *const exit_names[] = {
#define VMCU_EXIT_NAME(name, status, when) [status] = #name,
	VMCU_EXITS(VMCU_EXIT_NAME)
#undef VMCU_EXIT_NAME
};

void msg(const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	fputs("hil-vmcu: ", stderr);
	vfprintf(stderr, fmt, ap);
	fputc('\n', stderr);
	va_end(ap);
}

void log_on_exit(void (*hook)(void *), void *arg)
{
	exit_hook = hook;
	exit_arg = arg;
}

void log_exit_hook(void)
{
	if (exit_hook)
		exit_hook(exit_arg);
}

void die(int code, const char *fmt, ...)
{
	char line[512];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(line, sizeof(line), fmt, ap);
	va_end(ap);
	log_exit_hook();
	fprintf(stderr, "hil-vmcu: error: %s\n", line);
	status_error(code, line);
	exit(code);
}

/* simavr's log messages: keep the first error (the cause of a crash), show them on -v. */
static void logger(avr_t *avr, const int level, const char *fmt, va_list ap)
{
	(void)avr;
	char line[256];
	vsnprintf(line, sizeof(line), fmt, ap);
	/* strip colour escapes and the newline */
	char clean[256];
	size_t n = 0;
	for (const char *p = line; *p && n + 1 < sizeof(clean); p++) {
		if (*p == '\033') {
			while (*p && *p != 'm')
				p++;
			if (!*p)
				break;
			continue;
		}
		if (*p == '\n' || *p == '\r')
			continue;
		clean[n++] = *p;
	}
	while (n && clean[n - 1] == ' ')
		n--;
	clean[n] = 0;
	if (!n)
		return;
	const char *text = clean;
	if (strncmp(text, "CORE: *** ", 10) == 0)
		text += 10;
	/* keep the first error: the cause; "avr_sadly_crashed" and repeats follow it */
	if (level <= LOG_ERROR && !simavr_error[0] && strcmp(text, "avr_sadly_crashed") != 0)
		snprintf(simavr_error, sizeof(simavr_error), "%s", text);
	if (level <= LOG_ERROR && strstr(text, "Invalid Opcode"))
		crash_seen = 1;
	if (verbose || level <= LOG_ERROR)
		fprintf(stderr, "hil-vmcu: simavr: %s\n", clean);
}

void log_setup(int v, int fd)
{
	verbose = v;
	status_fd = fd;
	avr_global_logger_set(logger);
}

int log_verbose(void)
{
	return verbose;
}

const char *log_simavr_error(void)
{
	return simavr_error;
}

int log_crash_pending(void)
{
	return crash_seen;
}

void log_crash_handled(void)
{
	crash_seen = 0;
	simavr_error[0] = 0;
}

const char *json_str(char *buf, size_t size, const char *s)
{
	size_t n = 0;
	buf[n++] = '"';
	for (const unsigned char *p = (const unsigned char *)s; *p && n + 8 < size; p++) {
		if (*p == '"' || *p == '\\') {
			buf[n++] = '\\';
			buf[n++] = (char)*p;
		} else if (*p < 0x20) {
			n += (size_t)snprintf(buf + n, size - n, "\\u%04x", *p);
		} else {
			buf[n++] = (char)*p;
		}
	}
	buf[n++] = '"';
	buf[n] = 0;
	return buf;
}

/* One write() a line, so that a reader never sees half of one. */
void status_event(const char *event, const char *fields, ...)
{
	if (status_fd < 0)
		return;
	char line[2048];
	int n = snprintf(line, sizeof(line), "{\"event\":\"%s\"", event);
	va_list ap;
	va_start(ap, fields);
	n += vsnprintf(line + n, sizeof(line) - (size_t)n - 3, fields, ap);
	va_end(ap);
	if (n > (int)sizeof(line) - 3)
		n = (int)sizeof(line) - 3;
	line[n++] = '}';
	line[n++] = '\n';
	ssize_t r;
	do
		r = write(status_fd, line, (size_t)n);
	while (r < 0 && errno == EINTR);
}

void status_error(int code, const char *message)
{
	char m[1100];
	const char *name =
		code >= 0 && code < (int)(sizeof(exit_names) / sizeof(exit_names[0])) && exit_names[code]
			? exit_names[code]
			: "SIGNAL";
	status_event("error", ",\"code\":%d,\"name\":\"%s\",\"message\":%s", code, name,
	             json_str(m, sizeof(m), message));
}
