/*
 * vmcu_gdb.h: simavr's GDB server on the address of --gdb-host (vmcu_gdb.c).
 */
#ifndef VMCU_GDB_H
#define VMCU_GDB_H

#include "sim_avr.h"

/* the GDB server of avr on host:port (exit 2 if it cannot listen there), the AVR halted
 * until gdb continues it */
void start_gdb(avr_t *avr, const char *host, int port);

#endif /* VMCU_GDB_H */
