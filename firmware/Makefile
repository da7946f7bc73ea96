# hil-bench firmware: the portable controller core (core/) built for the host, and the same
# sources built unchanged with the AVR main loop (avr/) for the ATmega328P.
#
#   make -C firmware            avr + host
#   make -C firmware avr        build/avr/hil_fw.elf and .hex for SCENARIO (default
#                               paper-delay2: its controller mode and delays), BAUD
#                               (default: the protocol's, hil_bench.link.protocol); the
#                               clock and period come from hil_bench.codegen; prints
#                               avr-size, fails above the flash and static-RAM budgets
#                               (FLASH_MAX, RAM_MAX: board.mk, hil_bench/boards.py);
#                               MARKS=0 without the stage marks of the cycle profile;
#                               needs PY, a Python that imports hil_bench (board.mk)
#   make -C firmware host       build/host/libhilcore.so (what Python loads for SIL runs)
#   make -C firmware sanitize   build/sanitize/libhilcore.so with ASan+UBSan (tests)
#   make -C firmware clean

CORE_SRC := $(wildcard core/*.c)
CORE_HDR := $(wildcard core/*.h)
# The float reference of the step (tests only): in the host library, never on the AVR.
REF_SRC  := $(wildcard ref/*.c)
REF_HDR  := $(wildcard ref/*.h)
WARN     := -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wconversion -Wno-sign-conversion
HOST_CC  ?= cc
HOST_CFLAGS := -std=c99 -O2 -fPIC $(WARN)

.PHONY: all host sanitize avr clean FORCE
all: avr host

host: build/host/libhilcore.so
sanitize: build/sanitize/libhilcore.so

# Each product is written under a temporary name and renamed into place: a process that
# loads it meanwhile (a running SIL run, a virtual MCU) never sees half a file.
build/host/libhilcore.so: $(CORE_SRC) $(CORE_HDR) $(REF_SRC) $(REF_HDR) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -Icore -shared -o $@.tmp $(CORE_SRC) $(REF_SRC) -lm && mv -f $@.tmp $@

build/sanitize/libhilcore.so: $(CORE_SRC) $(CORE_HDR) $(REF_SRC) $(REF_HDR) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -O1 -g -fno-omit-frame-pointer \
	    -fsanitize=address,undefined -fno-sanitize-recover=all -DHIL_FX_CHECK -Icore -shared -o $@ $(CORE_SRC) \
	    $(REF_SRC) -lm

# --- AVR firmware ---------------------------------------------------------------------
SCENARIO  ?= paper-delay2
BAUD      ?=
AVR_BUILD ?= build/avr
# PY, MCU, FLASH_MAX, RAM_MAX: from hil_bench (see board.mk)
include board.mk
AVR_SRC   := $(CORE_SRC) $(wildcard avr/*.c) $(wildcard avr/*.S)
AVR_HDR   := $(CORE_HDR) $(wildcard avr/*.h)
# avr-gcc's double is float, and avr-libc's fabsf is fabs: -Wdouble-promotion is noise here.
AVR_CFLAGS = -mmcu=$(MCU) -Os -std=gnu99 \
	-Wall -Wextra -Werror -Wshadow -ffunction-sections -fdata-sections -Icore -I$(AVR_BUILD) \
	-include avr/hil_fixed.h
# The core's stage marks for the cycle profile (avr/hil_mark.h; docs/firmware.md). MARKS=0
# builds without them, to measure what they cost (give it its own AVR_BUILD).
MARKS ?= 1
ifeq ($(MARKS),1)
AVR_CFLAGS += -include avr/hil_mark.h
endif

avr: $(AVR_BUILD)/hil_fw.hex

# Regenerated from config/ on every build; the files change only when their values do.
# target_gen.h: F_CPU, BAUD and the period in cycles.
GEN := $(AVR_BUILD)/params_gen.h $(AVR_BUILD)/target_gen.h
$(AVR_BUILD)/params_gen.h: FORCE
	@mkdir -p $(@D)
	@cd .. && $(PY) -m hil_bench.codegen --scenario $(SCENARIO) $(if $(BAUD),--baud $(BAUD)) \
	    -o $(abspath $(@D)) >/dev/null
$(AVR_BUILD)/target_gen.h: $(AVR_BUILD)/params_gen.h

# The build id is a checksum of everything that goes into the image.
$(AVR_BUILD)/hil_fw.elf: $(AVR_SRC) $(AVR_HDR) $(GEN) Makefile
	@mkdir -p $(@D)
	avr-gcc $(AVR_CFLAGS) -DHIL_BUILD_ID=0x$$(cat $(AVR_SRC) $(AVR_HDR) $(GEN) \
	    | cksum | awk '{printf "%08x", $$1}')ul -Wl,--gc-sections -o $@.tmp $(AVR_SRC) -lm \
	    && mv -f $@.tmp $@

$(AVR_BUILD)/hil_fw.hex: $(AVR_BUILD)/hil_fw.elf
	avr-objcopy -O ihex -R .eeprom $< $@.tmp && mv -f $@.tmp $@
	@avr-size -C --mcu=$(MCU) $<
	@set -- $$(avr-size -A $< | awk '$$1==".text"{t=$$2} $$1==".data"{d=$$2} \
	    $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} END{print t+d, d+b+n}'); \
	echo "flash $$1 / $(FLASH_MAX) bytes, static RAM $$2 / $(RAM_MAX) bytes"; \
	if [ $$1 -gt $(FLASH_MAX) ] || [ $$2 -gt $(RAM_MAX) ]; then \
	    echo "firmware too big: flash $$1 > $(FLASH_MAX) or RAM $$2 > $(RAM_MAX)"; \
	    rm -f $@; exit 1; fi

clean:
	rm -rf build

# Optional fragments added by other parts of the firmware (protocol fuzzing, AVR build).
-include $(wildcard mk/*.mk)
