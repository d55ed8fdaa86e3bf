# Builds the simavr harness (host) and its AVR self-test program.
#   make -C firmware/sim        -> build/armctl_sim, build/echo_pulses.elf
# Needs: gcc, libsimavr-dev (headers + libsimavr.so), gcc-avr, avr-libc.
BUILD := build
SIMAVR_INC ?= /usr/include/simavr
CC ?= cc
CFLAGS ?= -O2 -g
CFLAGS += -std=gnu11 -Wall -Wextra -I$(SIMAVR_INC)
LDLIBS += -lsimavr -lm
AVR_CC ?= avr-gcc
AVR_CFLAGS := -mmcu=atmega328p -DF_CPU=16000000UL -Os -std=gnu11 -Wall -Wextra

.PHONY: all clean check-deps
all: check-deps $(BUILD)/armctl_sim $(BUILD)/echo_pulses.elf

check-deps:
	@test -f $(SIMAVR_INC)/sim_avr.h || { echo "missing libsimavr headers: apt-get install simavr libsimavr-dev" >&2; exit 1; }
	@command -v $(AVR_CC) >/dev/null || { echo "missing avr-gcc: apt-get install gcc-avr avr-libc binutils-avr" >&2; exit 1; }

$(BUILD):
	mkdir -p $@

$(BUILD)/armctl_sim: armctl_sim.c | $(BUILD)
	$(CC) $(CFLAGS) -o $@ $< $(LDFLAGS) $(LDLIBS)

$(BUILD)/echo_pulses.elf: tests/echo_pulses.c | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -o $@ $<

clean:
	rm -rf $(BUILD)
