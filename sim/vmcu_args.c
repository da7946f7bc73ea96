/*
 * vmcu_args.c: hil-vmcu's command line, into the options in g.
 */
#include <getopt.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <unistd.h>

#include "vmcu.h"
#include "vmcu_args.h"

static void usage(FILE *f)
{
	fputs("usage: hil-vmcu [options] [--elf] FIRMWARE.elf\n"
	      "       hil-vmcu [options] --bootloader BOOT.hex [--elf APP.elf]\n"
	      "  --elf FILE          firmware ELF to run\n"
	      "  --bootloader FILE   Intel HEX bootloader, run from its base address with\n"
	      "                      (without --elf) empty application flash\n"
	      "  --mcu NAME          MCU of the board (checked against the ELF; needed if the\n"
	      "                      ELF has no .mmcu section; default atmega328p with a bootloader)\n"
	      "  --freq HZ           clock of the board (same rules; needed with a bootloader alone)\n"
	      "  --link PATH         symlink to the pty's slave end\n"
	      "  --mode MODE         realtime or lockstep (default lockstep; realtime with a\n"
	      "                      bootloader, whose timeouts run on the MCU's clock)\n"
	      "  --step-ms MS        lockstep: emulated time from one burst of input to the next\n"
	      "                      (default 10; 0: input goes in as soon as it comes)\n"
	      "  --baud BAUD         the rate the host's end of the link runs at: a firmware\n"
	      "                      whose UART0 runs at another rate is refused (exit 2)\n"
	      "  --baud-tolerance PCT  how far off it may be, in percent (needed with --baud)\n"
	      "  --reset-on-open     external reset (MCUSR.EXTRF) whenever a client opens the\n"
	      "                      port, like a board's DTR auto-reset (default with a bootloader)\n"
	      "  --no-reset-on-open\n"
	      "  --vcd FILE          VCD trace: UART0 bytes and ports B, C, D\n"
	      "  --gdb PORT          GDB server on PORT (starts halted, waiting for gdb)\n"
	      "  --gdb-host HOST     address the GDB server listens on (default 127.0.0.1; it\n"
	      "                      has no authentication: anything else opens the AVR to\n"
	      "                      whoever reaches that address)\n"
	      "  --flash-out FILE    write the flash contents as Intel HEX on exit\n"
	      "  --profile FILE      cycles of the firmware's control step by stage, from its\n"
	      "                      marks in GPIOR0, one step a line (docs/vmcu.md)\n"
	      "  --cycles N          stop after N emulated cycles\n"
	      "  --exit-with-parent  stop when the process that started this one dies\n"
	      "  -v, --verbose       show simavr's messages and port events\n"
	      "SIGINT/SIGTERM/SIGHUP stop it (status 128 + the signal's number: 130, 143, 129);\n"
	      "SIGUSR1 gives an external reset.\n",
	      f);
}

void parse_args(int argc, char **argv)
{
	enum {
		O_ELF = 256,
		O_BOOT,
		O_MCU,
		O_FREQ,
		O_LINK,
		O_MODE,
		O_STEP,
		O_BAUD,
		O_BAUDTOL,
		O_RESET,
		O_NORESET,
		O_VCD,
		O_GDB,
		O_GDBHOST,
		O_FLASHOUT,
		O_PROFILE,
		O_CYCLES,
		O_PARENT
	};
	static const struct option opts[] = {
		{"elf", required_argument, 0, O_ELF},
		{"bootloader", required_argument, 0, O_BOOT},
		{"mcu", required_argument, 0, O_MCU},
		{"freq", required_argument, 0, O_FREQ},
		{"link", required_argument, 0, O_LINK},
		{"mode", required_argument, 0, O_MODE},
		{"step-ms", required_argument, 0, O_STEP},
		{"baud", required_argument, 0, O_BAUD},
		{"baud-tolerance", required_argument, 0, O_BAUDTOL},
		{"reset-on-open", no_argument, 0, O_RESET},
		{"no-reset-on-open", no_argument, 0, O_NORESET},
		{"vcd", required_argument, 0, O_VCD},
		{"gdb", required_argument, 0, O_GDB},
		{"gdb-host", required_argument, 0, O_GDBHOST},
		{"flash-out", required_argument, 0, O_FLASHOUT},
		{"profile", required_argument, 0, O_PROFILE},
		{"cycles", required_argument, 0, O_CYCLES},
		{"exit-with-parent", no_argument, 0, O_PARENT},
		{"verbose", no_argument, 0, 'v'},
		{"help", no_argument, 0, 'h'},
		{0, 0, 0, 0},
	};
	int c;
	char *end;
	while ((c = getopt_long(argc, argv, "vh", opts, NULL)) != -1) {
		switch (c) {
		case O_ELF: g.elf = optarg; break;
		case O_BOOT: g.bootloader = optarg; break;
		case O_MCU: g.mcu = optarg; break;
		case O_FREQ: {
			unsigned long v = strtoul(optarg, &end, 10);
			if (*end || v == 0 || v > 100000000UL)
				die(EXIT_USAGE, "bad --freq '%s'", optarg);
			g.freq = (uint32_t)v;
			break;
		}
		case O_LINK: g.link = optarg; break;
		case O_MODE:
			if (strcmp(optarg, "realtime") == 0)
				g.mode = MODE_REALTIME;
			else if (strcmp(optarg, "lockstep") == 0)
				g.mode = MODE_LOCKSTEP;
			else
				die(EXIT_USAGE, "bad --mode '%s' (realtime or lockstep)", optarg);
			break;
		case O_STEP:
			g.step_ms = strtod(optarg, &end);
			if (*end || g.step_ms < 0 || g.step_ms > 60000)
				die(EXIT_USAGE, "bad --step-ms '%s'", optarg);
			break;
		case O_BAUD:
			g.baud = strtoul(optarg, &end, 10);
			if (*end || !g.baud || g.baud > 100000000UL)
				die(EXIT_USAGE, "bad --baud '%s'", optarg);
			break;
		case O_BAUDTOL:
			g.baud_tolerance = strtod(optarg, &end);
			if (*end || !(g.baud_tolerance > 0 && g.baud_tolerance < 50))
				die(EXIT_USAGE, "bad --baud-tolerance '%s' (percent, above 0)", optarg);
			break;
		case O_RESET: g.reset_on_open = 1; break;
		case O_NORESET: g.reset_on_open = 0; break;
		case O_VCD: g.vcd_path = optarg; break;
		case O_GDB: {
			long v = strtol(optarg, &end, 10);
			if (*end || v <= 0 || v > 65535)
				die(EXIT_USAGE, "bad --gdb port '%s'", optarg);
			g.gdb_port = (int)v;
			break;
		}
		case O_GDBHOST: g.gdb_host = optarg; break;
		case O_FLASHOUT: g.flash_out = optarg; break;
		case O_PROFILE: g.profile_path = optarg; break;
		case O_CYCLES:
			g.cycle_limit = strtoull(optarg, &end, 10);
			if (*end || !g.cycle_limit)
				die(EXIT_USAGE, "bad --cycles '%s'", optarg);
			break;
		case O_PARENT: {
			/* stop (as on SIGTERM) when the process that started us dies */
			pid_t parent = getppid();
			prctl(PR_SET_PDEATHSIG, SIGTERM);
			if (getppid() != parent)
				exit(EXIT_SIGNAL + SIGTERM); /* as if it had come */
			break;
		}
		case 'v': g.verbose = 1; break;
		case 'h': usage(stdout); exit(0);
		default: usage(stderr); exit(EXIT_USAGE);
		}
	}
	if (optind < argc && !g.elf)
		g.elf = argv[optind++];
	if (optind < argc)
		die(EXIT_USAGE, "unexpected argument '%s'", argv[optind]);
	if (!g.elf && !g.bootloader)
		die(EXIT_USAGE, "give a firmware ELF (--elf) or a bootloader (--bootloader)");
	/* the tolerance's home is hil_bench/boards.py (USART_TOLERANCE): no copy of it here */
	if (g.baud && !g.baud_tolerance)
		die(EXIT_USAGE, "--baud needs --baud-tolerance PCT");
	if (g.gdb_host && !g.gdb_port)
		die(EXIT_USAGE, "--gdb-host needs --gdb PORT");
	if (!g.gdb_host)
		g.gdb_host = "127.0.0.1";
	if (g.reset_on_open < 0)
		g.reset_on_open = g.bootloader != NULL;
	/* bootloaders poll with timeouts on the MCU's clock: lockstep would run them out early */
	if (g.mode < 0)
		g.mode = g.bootloader ? MODE_REALTIME : MODE_LOCKSTEP;
	if (g.bootloader && !g.elf) {
		if (!g.mcu)
			g.mcu = "atmega328p";
		if (!g.freq)
			die(EXIT_USAGE, "a bootloader HEX does not give the board's clock: give --freq");
	}
}
