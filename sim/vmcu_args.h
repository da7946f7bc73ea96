/*
 * vmcu_args.h: hil-vmcu's command line (vmcu_args.c).
 */
#ifndef VMCU_ARGS_H
#define VMCU_ARGS_H

#include "vmcu.h"

/* The options, with their defaults; --help exits 0, a bad option exits 2. */
const struct vmcu_opts *parse_args(int argc, char **argv);

#endif /* VMCU_ARGS_H */
