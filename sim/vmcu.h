/*
 * vmcu.h: the state that the parts of hil-vmcu share (see hil_vmcu.c for what the program
 * does). Each part keeps the rest of its state to itself:
 *
 *   hil_vmcu.c    main: simavr's log, the run loop, the report and the exit
 *   vmcu_args.c   the command line
 *   vmcu_pty.c    the pty bridge: UART0 <-> queues <-> pty, the link, the signals
 *   vmcu_pace.c   emulated time against wall time: realtime pacing, lockstep steps
 *   vmcu_load.c   the AVR and its flash: ELF checks, Intel HEX in and out, bootloader
 *   vmcu_prof.c   the cycle profile of the firmware's marked stages (--profile)
 *   vmcu_gdb.c    simavr's GDB server, on the address of --gdb-host (--gdb)
 */
#ifndef VMCU_H
#define VMCU_H

#include <signal.h>
#include <stdint.h>

#include "avr_uart.h"
#include "sim_avr.h"

/* exit status (hil_vmcu.c's header comment says when) */
enum {
	EXIT_STOPPED = 0,
	EXIT_RUNTIME = 1,
	EXIT_USAGE = 2,
	EXIT_CRASHED = 3,
	EXIT_HALTED = 4,
	EXIT_SIGNAL = 128, /* + n: stopped by signal n */
};

enum { MODE_REALTIME, MODE_LOCKSTEP };

struct vmcu {
	/* options */
	const char *elf, *bootloader, *mcu, *link, *vcd_path, *flash_out, *profile_path;
	uint32_t freq;
	int mode;
	int gdb_port;
	const char *gdb_host; /* the GDB server's address: 127.0.0.1 unless --gdb-host */
	int reset_on_open;    /* -1: default (on with a bootloader) */
	int verbose;
	double step_ms;
	unsigned long baud;    /* --baud: the host's rate, 0: not checked */
	double baud_tolerance; /* --baud-tolerance: how far the firmware's may be off [%] */
	uint64_t cycle_limit;

	/* simulation */
	avr_t *avr;
	avr_uart_t *uart;
	uint32_t boot_base; /* bootloader start (byte address), 0 without one */
	avr_cycle_count_t last_rx_cycle;
	avr_cycle_count_t step_start; /* lockstep: emulated start of the current step */
	avr_cycle_count_t rx_release; /* lockstep: no input into the UART before this cycle */

	/* control */
	volatile sig_atomic_t stop_signal;
	int reset_pending;

	/* counters for the report */
	uint64_t rx_bytes, tx_bytes;
	uint64_t sleep_cycles, lag_events;
	int64_t frozen_ns;
};

extern struct vmcu g;

/* "hil-vmcu: ..." on stderr */
void msg(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
/* "hil-vmcu: error: ..." on stderr, the link removed, exit(code) */
void die(int code, const char *fmt, ...) __attribute__((noreturn, format(printf, 2, 3)));

#endif /* VMCU_H */
