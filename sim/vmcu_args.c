/*
 * vmcu_args.c: hil-vmcu's command line, into a const struct vmcu_opts.
 */
#include <fcntl.h>
#include <getopt.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <unistd.h>

#include "vmcu.h"
#include "vmcu_args.h"
#include "vmcu_log.h"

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
	      "  --status-fd FD      one JSON object a line on FD: ready, lag, report, error\n"
	      "                      (docs/vmcu.md)\n"
	      "  --exit-with-parent  stop when the process that started this one dies\n"
	      "  -v, --verbose       show simavr's messages and port events\n"
	      "SIGINT/SIGTERM/SIGHUP stop it (status 128 + the signal's number: 130, 143, 129);\n"
	      "SIGUSR1 gives an external reset.\n",
	      f);
}

static const char *const mode_names[] = {
#define VMCU_MODE_ARG(name, arg) [MODE_##name] = arg,
	VMCU_MODES(VMCU_MODE_ARG)
#undef VMCU_MODE_ARG
};

const char *mode_name(enum vmcu_mode mode)
{
	return mode_names[mode];
}

/* --mode MODE, one of VMCU_MODES; exit 2 naming them otherwise */
static enum vmcu_mode parse_mode(const char *arg)
{
	char all[128] = "";
	for (int m = 0; m < MODE_COUNT; m++) {
		if (strcmp(arg, mode_names[m]) == 0)
			return (enum vmcu_mode)m;
		snprintf(all + strlen(all), sizeof(all) - strlen(all), "%s%s", m ? " or " : "",
		         mode_names[m]);
	}
	die(EXIT_USAGE, "bad --mode '%s' (%s)", arg, all);
}

const struct vmcu_opts *parse_args(int argc, char **argv)
{
	static struct vmcu_opts o = {.step_ms = 10.0, .status_fd = -1};
	int mode = -1, reset_on_open = -1; /* -1: the default, which depends on the rest */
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
		O_STATUS,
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
		{"status-fd", required_argument, 0, O_STATUS},
		{"exit-with-parent", no_argument, 0, O_PARENT},
		{"verbose", no_argument, 0, 'v'},
		{"help", no_argument, 0, 'h'},
		{0, 0, 0, 0},
	};
	int c;
	char *end;
	while ((c = getopt_long(argc, argv, "vh", opts, NULL)) != -1) {
		switch (c) {
		case O_ELF: o.elf = optarg; break;
		case O_BOOT: o.bootloader = optarg; break;
		case O_MCU: o.mcu = optarg; break;
		case O_FREQ: {
			unsigned long v = strtoul(optarg, &end, 10);
			if (*end || v == 0 || v > 100000000UL)
				die(EXIT_USAGE, "bad --freq '%s'", optarg);
			o.freq = (uint32_t)v;
			break;
		}
		case O_LINK: o.link = optarg; break;
		case O_MODE: mode = (int)parse_mode(optarg); break;
		case O_STEP:
			o.step_ms = strtod(optarg, &end);
			if (*end || o.step_ms < 0 || o.step_ms > 60000)
				die(EXIT_USAGE, "bad --step-ms '%s'", optarg);
			break;
		case O_BAUD:
			o.baud = strtoul(optarg, &end, 10);
			if (*end || !o.baud || o.baud > 100000000UL)
				die(EXIT_USAGE, "bad --baud '%s'", optarg);
			break;
		case O_BAUDTOL:
			o.baud_tolerance = strtod(optarg, &end);
			if (*end || !(o.baud_tolerance > 0 && o.baud_tolerance < 50))
				die(EXIT_USAGE, "bad --baud-tolerance '%s' (percent, above 0)", optarg);
			break;
		case O_RESET: reset_on_open = 1; break;
		case O_NORESET: reset_on_open = 0; break;
		case O_VCD: o.vcd_path = optarg; break;
		case O_GDB: {
			long v = strtol(optarg, &end, 10);
			if (*end || v <= 0 || v > 65535)
				die(EXIT_USAGE, "bad --gdb port '%s'", optarg);
			o.gdb_port = (int)v;
			break;
		}
		case O_GDBHOST: o.gdb_host = optarg; break;
		case O_FLASHOUT: o.flash_out = optarg; break;
		case O_PROFILE: o.profile_path = optarg; break;
		case O_CYCLES:
			o.cycle_limit = strtoull(optarg, &end, 10);
			if (*end || !o.cycle_limit)
				die(EXIT_USAGE, "bad --cycles '%s'", optarg);
			break;
		case O_STATUS: {
			long v = strtol(optarg, &end, 10);
			if (*end || v < 0 || v > 1 << 20 || fcntl((int)v, F_GETFD) < 0)
				die(EXIT_USAGE, "bad --status-fd '%s': not an open file descriptor", optarg);
			o.status_fd = (int)v;
			log_setup(0, o.status_fd); /* what is wrong with the rest goes there too */
			break;
		}
		case O_PARENT: {
			/* stop (as on SIGTERM) when the process that started us dies */
			pid_t parent = getppid();
			prctl(PR_SET_PDEATHSIG, SIGTERM);
			if (getppid() != parent)
				exit(EXIT_SIGNAL + SIGTERM); /* as if it had come */
			break;
		}
		case 'v': o.verbose = 1; break;
		case 'h': usage(stdout); exit(0);
		default: usage(stderr); exit(EXIT_USAGE);
		}
	}
	if (optind < argc && !o.elf)
		o.elf = argv[optind++];
	if (optind < argc)
		die(EXIT_USAGE, "unexpected argument '%s'", argv[optind]);
	if (!o.elf && !o.bootloader)
		die(EXIT_USAGE, "give a firmware ELF (--elf) or a bootloader (--bootloader)");
	/* the tolerance's home is hil_bench/boards.py (USART_TOLERANCE): no copy of it here */
	if (o.baud && !o.baud_tolerance)
		die(EXIT_USAGE, "--baud needs --baud-tolerance PCT");
	if (o.gdb_host && !o.gdb_port)
		die(EXIT_USAGE, "--gdb-host needs --gdb PORT");
	if (!o.gdb_host)
		o.gdb_host = "127.0.0.1";
	o.reset_on_open = reset_on_open < 0 ? o.bootloader != NULL : reset_on_open;
	/* bootloaders poll with timeouts on the MCU's clock: lockstep would run them out early */
	if (mode < 0)
		mode = o.bootloader ? MODE_REALTIME : MODE_LOCKSTEP;
	o.mode = (enum vmcu_mode)mode;
	if (o.bootloader && !o.elf) {
		if (!o.mcu)
			o.mcu = "atmega328p";
		if (!o.freq)
			die(EXIT_USAGE, "a bootloader HEX does not give the board's clock: give --freq");
	}
	return &o;
}
