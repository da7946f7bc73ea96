# hil-bench firmware: the portable controller core (core/) built for the host.
# Later targets (AVR firmware) build the same core/ sources unchanged for the ATmega328P.
#
#   make -C firmware host       build/host/libhilcore.so (what Python loads for SIL runs)
#   make -C firmware sanitize   build/sanitize/libhilcore.so with ASan+UBSan (tests)
#   make -C firmware clean

CORE_SRC := $(wildcard core/*.c)
CORE_HDR := $(wildcard core/*.h)
WARN     := -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wconversion -Wno-sign-conversion
HOST_CC  ?= cc
HOST_CFLAGS := -std=c99 -O2 -fPIC $(WARN)

.PHONY: all host sanitize clean
all: host

host: build/host/libhilcore.so
sanitize: build/sanitize/libhilcore.so

build/host/libhilcore.so: $(CORE_SRC) $(CORE_HDR) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -shared -o $@ $(CORE_SRC) -lm

build/sanitize/libhilcore.so: $(CORE_SRC) $(CORE_HDR) Makefile
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -O1 -g -fno-omit-frame-pointer \
	    -fsanitize=address,undefined -fno-sanitize-recover=all -shared -o $@ $(CORE_SRC) -lm

clean:
	rm -rf build

# Optional fragments added by other parts of the firmware (protocol fuzzing, AVR build).
-include $(wildcard mk/*.mk)
