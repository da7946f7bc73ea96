# The board's constants for firmware/Makefile and sim/Makefile: MCU, F_CPU (its clock) and
# the firmware image's budgets FLASH_MAX and RAM_MAX (bytes). Their home is
# hil_bench/boards.py. hil_bench.build passes them on make's command line; a make by hand
# asks PY for them (python -m hil_bench.boards), once, when a recipe first needs one.
#
# PY: a Python that imports hil_bench and its dependencies (pip install -e . or the
# project's .venv). Default: the project's .venv/bin/python if there is one, else python3.
# hil_bench.build passes the interpreter it runs in.

BOARD_ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))..)
PY ?= $(firstword $(wildcard $(BOARD_ROOT)/.venv/bin/python) python3)

# Each variable, the first time it is expanded, sets all four (simple variables from then on).
board_vars = $(strip $(foreach v,$(or $(shell cd $(BOARD_ROOT) && $(PY) -m hil_bench.boards),\
    $(error PY=$(PY) cannot run hil_bench.boards: give PY=a Python that imports hil_bench)),\
    $(eval $(v))))
MCU       ?= $(board_vars)$(MCU)
F_CPU     ?= $(board_vars)$(F_CPU)
FLASH_MAX ?= $(board_vars)$(FLASH_MAX)
RAM_MAX   ?= $(board_vars)$(RAM_MAX)
