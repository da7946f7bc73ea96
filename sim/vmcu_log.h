/*
 * vmcu_log.h: hil-vmcu's messages (vmcu_log.c), the leaf every part may use.
 *
 * Humans read stderr ("hil-vmcu: ..."); hil_bench/vmcu.py reads the status lines, one JSON
 * object a line on --status-fd (docs/vmcu.md), and never the human text.
 */
#ifndef VMCU_LOG_H
#define VMCU_LOG_H

#include <stdarg.h>
#include <stddef.h>

/* "hil-vmcu: ..." on stderr */
void msg(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
/* The end of a failed start or run: "hil-vmcu: error: ..." on stderr, the error status line,
 * the exit hook (the link removed), exit(code) */
void die(int code, const char *fmt, ...) __attribute__((noreturn, format(printf, 2, 3)));
/* what die() and the last words (log_exit_hook) run before exiting: one hook, one argument */
void log_on_exit(void (*hook)(void *), void *arg);
void log_exit_hook(void);

/* -v: simavr's messages too; the status lines go to fd (-1: nowhere) */
void log_setup(int verbose, int status_fd);
int log_verbose(void);
/* simavr's first error message ("" if none), and whether it reported an invalid opcode
 * (simavr logs it and carries on: a real AVR would not); log_crash_handled() clears both */
const char *log_simavr_error(void);
int log_crash_pending(void);
void log_crash_handled(void);

/* One status line: {"event":"EVENT",FIELDS}, FIELDS a printf format of JSON members (",..."
 * already comma-led, or ""); strings in it go through json_str. */
void status_event(const char *event, const char *fields, ...) __attribute__((format(printf, 2, 3)));
/* s as a JSON string, quotes included, into buf (cut to fit) */
const char *json_str(char *buf, size_t size, const char *s);
/* the error status line for an exit with code and its message */
void status_error(int code, const char *message);

#endif /* VMCU_LOG_H */
