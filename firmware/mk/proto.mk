# Protocol decoder fuzzing (included by firmware/Makefile).
#
#   make -C firmware fuzz FUZZ_SECONDS=N   run the fuzz target for N seconds (default 10),
#                                          print the number of inputs, fail on any finding
#   make -C firmware fuzz FUZZ_ENGINE=standalone   force the gcc random-stream driver
#
# Engine: libFuzzer (Debian: clang, libclang-rt-14-dev) when clang can link it, otherwise
# a standalone driver that feeds random streams; both under ASan + UBSan, aborting on the
# first report.

FUZZ_SECONDS ?= 10
FUZZ_ENGINE  ?=
FUZZ_DIR     := build/fuzz
FUZZ_SAN     := -fsanitize=address,undefined -fno-sanitize-recover=all
FUZZ_CFLAGS  := -std=c99 -O1 -g -fno-omit-frame-pointer $(WARN)
FUZZ_SRC     := fuzz/fuzz_proto.c core/hil_proto.c
FUZZ_DEPS    := $(FUZZ_SRC) $(wildcard core/hil_proto*.h) mk/proto.mk

# The engine: FUZZ_ENGINE, else probed when the fuzz target runs (in its recipe: a probe
# at parse time cost every make of this directory a clang run, 0.2 s).
FUZZ_PROBE := printf 'int LLVMFuzzerTestOneInput(const char *d, long n) { (void)d; (void)n; return 0; }\n' \
	| clang -fsanitize=fuzzer -x c - -o /dev/null 2>/dev/null

.PHONY: fuzz fuzz-libfuzzer fuzz-standalone
fuzz:
	@engine="$(FUZZ_ENGINE)"; \
	if [ -z "$$engine" ]; then if $(FUZZ_PROBE); then engine=libfuzzer; else engine=standalone; fi; fi; \
	$(MAKE) --no-print-directory fuzz-$$engine

fuzz-libfuzzer: $(FUZZ_DIR)/fuzz_proto_libfuzzer
	@mkdir -p $(FUZZ_DIR)/corpus
	@echo "fuzz: libfuzzer, $(FUZZ_SECONDS) s"
	@./$< -max_total_time=$(FUZZ_SECONDS) -print_final_stats=1 -max_len=512 \
	    $(FUZZ_DIR)/corpus >$(FUZZ_DIR)/fuzz.log 2>&1 || \
	    { tail -n 40 $(FUZZ_DIR)/fuzz.log; echo "fuzz: FINDING (log: firmware/$(FUZZ_DIR)/fuzz.log)"; exit 1; }
	@grep -E '^(Done|stat::number_of_executed_units)' $(FUZZ_DIR)/fuzz.log
	@echo "fuzz: no finding"

fuzz-standalone: $(FUZZ_DIR)/fuzz_proto_standalone
	@echo "fuzz: standalone, $(FUZZ_SECONDS) s"
	@./$< $(FUZZ_SECONDS)

$(FUZZ_DIR)/fuzz_proto_libfuzzer: $(FUZZ_DEPS)
	@mkdir -p $(@D)
	clang $(FUZZ_CFLAGS) -fsanitize=fuzzer $(FUZZ_SAN) -o $@ $(FUZZ_SRC)

$(FUZZ_DIR)/fuzz_proto_standalone: $(FUZZ_DEPS) fuzz/fuzz_main.c
	@mkdir -p $(@D)
	$(HOST_CC) $(FUZZ_CFLAGS) $(FUZZ_SAN) -o $@ $(FUZZ_SRC) fuzz/fuzz_main.c
