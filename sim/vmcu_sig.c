/*
 * vmcu_sig.c: the signals. A handler can reach nothing but this file's flags and pipe.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <string.h>
#include <unistd.h>

#include "vmcu.h"
#include "vmcu_log.h"
#include "vmcu_sig.h"

static volatile sig_atomic_t stop_signal;
static int with_gdb;
static int sigpipe[2] = {-1, -1};

static void on_alarm(int sig)
{
	/* stuck in simavr's GDB server (it waits in accept() for gdb to come back) */
	static const char line[] = "hil-vmcu: stopped while the GDB server waited for gdb\n";
	(void)sig;
	log_exit_hook();
	ssize_t r = write(STDERR_FILENO, line, sizeof(line) - 1);
	(void)r;
	_exit(EXIT_SIGNAL + stop_signal);
}

static void on_signal(int sig)
{
	char c = sig == SIGUSR1 ? 'r' : 's';
	if (sig != SIGUSR1) {
		stop_signal = sig;
		if (with_gdb)
			alarm(1);
	}
	int e = errno;
	ssize_t r = write(sigpipe[1], &c, 1);
	(void)r;
	errno = e;
}

void sig_setup(int gdb)
{
	with_gdb = gdb;
	if (pipe2(sigpipe, O_CLOEXEC | O_NONBLOCK) != 0)
		die(EXIT_RUNTIME, "pipe: %s", strerror(errno));
	struct sigaction sa;
	memset(&sa, 0, sizeof(sa));
	sa.sa_handler = on_signal;
	sigemptyset(&sa.sa_mask);
	sigaction(SIGINT, &sa, NULL);
	sigaction(SIGTERM, &sa, NULL);
	sigaction(SIGHUP, &sa, NULL);
	sigaction(SIGUSR1, &sa, NULL);
	sa.sa_handler = on_alarm;
	sigaction(SIGALRM, &sa, NULL);
	signal(SIGPIPE, SIG_IGN);
}

int sig_fd(void)
{
	return sigpipe[0];
}

int sig_drain(void)
{
	char buf[64];
	ssize_t n;
	int reset = 0;
	while ((n = read(sigpipe[0], buf, sizeof(buf))) > 0)
		for (ssize_t i = 0; i < n; i++)
			reset |= buf[i] == 'r';
	return reset;
}

int sig_stop(void)
{
	return stop_signal;
}
