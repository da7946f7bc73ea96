# hil-bench virtual MCU: hil-vmcu on libsimavr, and the tiny firmware its tests run.
#
#   make -C sim            build/hil-vmcu, and build/boot/optiboot_atmega328.hex if
#                          Debian's arduino-core-avr (optiboot's source) is installed
#   make -C sim testfw     build/testfw/*.elf, *.hex (test firmware, avr-gcc)
#   make -C sim clean

CC      ?= cc
CFLAGS  ?= -O2 -g
WARN    := -Wall -Wextra -Werror -Wshadow
# one program across its parts: the run loop calls into them at every instruction
LTO     := -flto=auto
SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
# simavr's headers are not warning-clean: include them as system headers
SIMAVR_ISYSTEM := $(patsubst -I%,-isystem %,$(SIMAVR_CFLAGS))
LDLIBS  := -lsimavr -lelf -lutil -lpthread

AVR_CC     ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
# The test firmware and optiboot are for the board's MCU and clock (MCU, F_CPU): hil_bench
# passes them, a make by hand asks PY (../firmware/board.mk). hil-vmcu needs neither.
include ../firmware/board.mk
AVR_CFLAGS = -mmcu=$(MCU) -DF_CPU=$(F_CPU)UL -Os -std=gnu99 -Wall -Wextra -Werror
MMCU       = -DWITH_MMCU $(SIMAVR_ISYSTEM) -DMMCU_NAME='"$(MCU)"'

B  := build
OPTIBOOT_SRC ?= /usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot
TB := build/testfw
TESTFW := $(TB)/echo.elf $(TB)/echo.hex $(TB)/echo115k.elf $(TB)/ticks.elf \
          $(TB)/crash.elf $(TB)/halt.elf $(TB)/stream.elf $(TB)/nommcu.elf $(TB)/tiny85.elf $(TB)/m2560.elf

.PHONY: all testfw boot clean
all: $(B)/hil-vmcu $(if $(wildcard $(OPTIBOOT_SRC)/optiboot.c),boot)

# The Uno's bootloader (optiboot 4.4, 115,200 baud, the Uno's settings), built from the
# source in Debian's arduino-core-avr. Its prebuilt optiboot_atmega328.hex does not work:
# built with a newer avr-gcc it is 532 bytes, runs past the end of the 32 KiB flash
# (watchdogConfig and appStart sit at 0x7ff8-0x8013) and its version record overwrites an
# instruction at 0x7ffe. The size flags below bring the same source down to 502 bytes.
OPTIBOOT_CFLAGS = -g -Wall -Os -fno-inline-small-functions -fno-split-wide-types -mshort-calls \
    -mstrict-X -fno-tree-scev-cprop -fno-jump-tables -mrelax -fno-move-loop-invariants \
    -mmcu=$(MCU) -DF_CPU=$(F_CPU)L -DLED_START_FLASHES=3 -DBAUD_RATE=115200
OPTIBOOT_LDFLAGS := -Wl,--section-start=.text=0x7e00 -Wl,--section-start=.version=0x7ffe \
    -Wl,--relax -Wl,--gc-sections -nostartfiles -nostdlib
boot: $(B)/boot/optiboot_atmega328.hex

$(B)/boot/optiboot_atmega328.elf: $(OPTIBOOT_SRC)/optiboot.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(OPTIBOOT_CFLAGS) $(OPTIBOOT_LDFLAGS) -I$(OPTIBOOT_SRC) -o $@ $<
	@size=$$(avr-size -A $@ | awk '$$1==".text"{print $$2}'); \
	  if [ "$$size" -gt 510 ]; then echo "optiboot is $$size bytes: too big" >&2; exit 1; fi
$(B)/boot/optiboot_atmega328.hex: $(B)/boot/optiboot_atmega328.elf
	$(AVR_OBJCOPY) -O ihex -j .text -j .version --set-section-flags .version=alloc,load $< $@

# hil-vmcu from its parts (vmcu.h lists them). -MMD -MP write each object's header
# dependencies next to it (build/obj/*.d), so that editing a header rebuilds what uses it.
VMCU_SRC := hil_vmcu.c vmcu_args.c vmcu_gdb.c vmcu_load.c vmcu_log.c vmcu_pace.c vmcu_prof.c vmcu_pty.c \
            vmcu_sig.c
VMCU_OBJ := $(VMCU_SRC:%.c=$(B)/obj/%.o)

$(B)/hil-vmcu: $(VMCU_OBJ)
	$(CC) $(CFLAGS) $(LTO) $(LDFLAGS) -o $@.tmp $(VMCU_OBJ) $(LDLIBS) && mv -f $@.tmp $@

$(B)/obj/%.o: %.c Makefile
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) $(LTO) $(WARN) -std=gnu11 $(SIMAVR_ISYSTEM) -MMD -MP -c -o $@ $<

-include $(VMCU_OBJ:.o=.d)

testfw: $(TESTFW)

$(TB)/echo.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -o $@ $<
$(TB)/echo115k.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -DBAUD=115200UL -o $@ $<
$(TB)/ticks.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -DTICKS -o $@ $<
$(TB)/crash.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -DCRASH -o $@ $<
$(TB)/halt.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -DHALT -o $@ $<
$(TB)/stream.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(MMCU) -DSTREAM -o $@ $<
# the echo without a .mmcu section: MCU and clock come from --mcu/--freq
$(TB)/nommcu.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) -o $@ $<
# ELFs for the wrong MCU: one says so in .mmcu, one only by its architecture
$(TB)/tiny85.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) -mmcu=attiny85 -DF_CPU=$(F_CPU)UL -Os -Wall -Wextra -Werror -DNOTHING \
	    -DWITH_MMCU $(SIMAVR_ISYSTEM) -DMMCU_NAME='"attiny85"' -o $@ $<
$(TB)/m2560.elf: testfw/testfw.c Makefile
	@mkdir -p $(@D)
	$(AVR_CC) -mmcu=atmega2560 -DF_CPU=$(F_CPU)UL -Os -Wall -Wextra -Werror -DNOTHING -o $@ $<

$(TB)/%.hex: $(TB)/%.elf
	$(AVR_OBJCOPY) -O ihex -j .text -j .data $< $@

clean:
	rm -rf $(B)
