/*
 * vmcu.h: what every part of hil-vmcu agrees on: the exit status, the time modes and the
 * options. hil-vmcu is a small main (hil_vmcu.c) on parts that each own their state, in
 * simavr's style of boards on parts:
 *
 *   vmcu_log.c    leaf: messages on stderr, die(), simavr's log, the status line (JSON)
 *   vmcu_args.c   the command line into a const struct vmcu_opts
 *   vmcu_sig.c    the signals: stop and reset requests, a self-pipe to wait on
 *   vmcu_load.c   the AVR and its flash: ELF checks, Intel HEX in and out, bootloader
 *   vmcu_pty.c    the pty bridge (struct vmcu_pty): UART0 <-> queues <-> pty, the link
 *   vmcu_pace.c   the pacer (struct vmcu_pace): emulated time against wall time
 *   vmcu_prof.c   the cycle profile of the firmware's marked stages (--profile)
 *   vmcu_gdb.c    simavr's GDB server, on the address of --gdb-host (--gdb)
 *
 * The pty bridge and the pacer meet at one callback: the bridge tells the pacer that bytes
 * came from the host or that output is about to go to it (struct vmcu_pty's on_event); the
 * pacer calls the bridge's functions.
 *
 * The two tables below are hil-vmcu's contract with hil_bench/vmcu.py (docs/vmcu.md):
 * tests/test_vmcu_contract.py reads them from this file and checks the Python side.
 */
#ifndef VMCU_H
#define VMCU_H

#include <stdint.h>

/* Exit status: X(NAME, STATUS, WHEN). SIGNAL is a base: 128 + n, stopped by signal n (130
 * SIGINT, 143 SIGTERM, 129 SIGHUP), as a shell reports a process killed by it. */
#define VMCU_EXITS(X)                                                                    \
	X(STOPPED, 0, "stopped by --cycles")                                                 \
	X(RUNTIME, 1, "run-time failure (the pty)")                                          \
	X(USAGE, 2, "bad usage, or the firmware cannot be loaded or runs at the wrong baud") \
	X(CRASHED, 3, "the firmware crashed")                                                \
	X(HALTED, 4, "the firmware halted (sleep with interrupts disabled)")                 \
	X(SIGNAL, 128, "128 + n: stopped by signal n")

#define VMCU_EXIT_ENUM(name, status, when) EXIT_##name = status,
enum { VMCU_EXITS(VMCU_EXIT_ENUM) };
#undef VMCU_EXIT_ENUM

/* The time modes (--mode), in the order of hil_bench.runner.pacing.PACINGS: X(NAME, ARG) */
#define VMCU_MODES(X)       \
	X(REALTIME, "realtime") \
	X(LOCKSTEP, "lockstep")

#define VMCU_MODE_ENUM(name, arg) MODE_##name,
enum vmcu_mode { VMCU_MODES(VMCU_MODE_ENUM) MODE_COUNT };
#undef VMCU_MODE_ENUM

/* "realtime", "lockstep" */
const char *mode_name(enum vmcu_mode mode);

/* The command line, parsed once (vmcu_args.c) and read-only from then on. */
struct vmcu_opts {
	const char *elf, *bootloader, *link, *vcd_path, *flash_out, *profile_path;
	const char *mcu; /* --mcu, NULL: from the ELF (atmega328p with a bootloader alone) */
	uint32_t freq;   /* --freq, 0: from the ELF */
	enum vmcu_mode mode;
	int gdb_port;         /* 0: no GDB server */
	const char *gdb_host; /* the GDB server's address: 127.0.0.1 unless --gdb-host */
	int reset_on_open;    /* an external reset when a client opens the port */
	int verbose;
	int status_fd;         /* --status-fd: the JSON status lines, -1: none */
	double step_ms;        /* lockstep: emulated time from one burst of input to the next */
	unsigned long baud;    /* --baud: the host's rate, 0: not checked */
	double baud_tolerance; /* --baud-tolerance: how far the firmware's may be off [%] */
	uint64_t cycle_limit;  /* --cycles, 0: none */
};

#endif /* VMCU_H */
