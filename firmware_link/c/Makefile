# C99 reference of the serial link: host test, fuzzers, a freestanding-build check.
#   make test          vectors + a short standalone sanitizer fuzz run
#   make fuzz-libfuzzer FUZZ_SECONDS=60   (needs clang with libFuzzer)
# BUILD=dir puts the binaries elsewhere (the test suite uses a temp dir).

CC      ?= gcc
CLANG   ?= clang
BUILD   ?= build
VECTORS ?= ../test_vectors.json
FUZZ_SECONDS ?= 3
WARN    := -std=c99 -Wall -Wextra -Wpedantic -Wshadow -Werror
CFLAGS  ?= -O1 -g
SAN     := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
LIB     := ranging_link.c ranging_link.h

.PHONY: all test vectors fuzz fuzz-libfuzzer freestanding clean

all: $(BUILD)/test_host $(BUILD)/fuzz_standalone

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/test_host: test_host.c $(LIB) | $(BUILD)
	$(CC) $(WARN) $(CFLAGS) $(SAN) test_host.c ranging_link.c -o $@

$(BUILD)/fuzz_standalone: fuzz_decoder.c $(LIB) | $(BUILD)
	$(CC) $(WARN) $(CFLAGS) $(SAN) -DRL_STANDALONE_FUZZ fuzz_decoder.c ranging_link.c -o $@

$(BUILD)/fuzz_libfuzzer: fuzz_decoder.c $(LIB) | $(BUILD)
	$(CLANG) $(WARN) $(CFLAGS) -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
	    fuzz_decoder.c ranging_link.c -o $@

# The library itself: strict warnings incl. -Wconversion, freestanding, no libc symbols used.
freestanding: | $(BUILD)
	$(CC) $(WARN) -Wconversion -O2 -ffreestanding -c ranging_link.c -o $(BUILD)/ranging_link.o
	@undef=$$(nm -u $(BUILD)/ranging_link.o); \
	if [ -n "$$undef" ]; then echo "ranging_link.o needs: $$undef"; exit 1; fi; \
	echo "ranging_link.o: freestanding, no external symbols"

vectors: $(BUILD)/test_host
	$(BUILD)/test_host vectors $(VECTORS)

fuzz: $(BUILD)/fuzz_standalone
	$(BUILD)/fuzz_standalone $(FUZZ_SECONDS)

fuzz-libfuzzer: $(BUILD)/fuzz_libfuzzer
	$(BUILD)/fuzz_libfuzzer -max_total_time=$(FUZZ_SECONDS) -max_len=1024

test: freestanding vectors fuzz

clean:
	rm -rf $(BUILD)
