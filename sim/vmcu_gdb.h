/*
 * vmcu_gdb.h: simavr's GDB server on the address of --gdb-host (vmcu_gdb.c).
 */
#ifndef VMCU_GDB_H
#define VMCU_GDB_H

/* the GDB server on g.gdb_host:g.gdb_port (exit 2 if it cannot listen there), the AVR
 * halted until gdb continues it */
void start_gdb(void);

#endif /* VMCU_GDB_H */
