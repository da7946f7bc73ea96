/*
 * vmcu_sig.h: the signals (vmcu_sig.c). SIGINT/SIGTERM/SIGHUP ask to stop, SIGUSR1 for an
 * external reset; the handlers only set a flag and write to a self-pipe that the waits poll.
 */
#ifndef VMCU_SIG_H
#define VMCU_SIG_H

/* the handlers and the self-pipe; gdb: a stop waits at most 1 s for simavr's GDB server */
void sig_setup(int gdb);
/* the self-pipe's read end, readable when a signal came */
int sig_fd(void);
/* read the self-pipe; returns 1 if an external reset was asked for since the last call */
int sig_drain(void);
/* the signal asked to stop, 0 if none */
int sig_stop(void);

#endif /* VMCU_SIG_H */
