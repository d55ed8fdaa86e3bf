# armctl firmware for the Arduino Uno.
#   make                          build/armctl_firmware.elf and .hex (avr-gcc + Debian arduino-core-avr)
#   make test                     host unit tests against protocol/vectors.txt, then the fuzz test
#   make size                     flash and RAM use of the elf
#   make upload PORT=/dev/ttyACM0 flash it with avrdude through the Uno bootloader
# The build id reported in HELLO is the git commit (8 hex digits) or, outside git, the UTC date.

ARDUINO_DIR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR := $(ARDUINO_DIR)/cores/arduino
VARIANT_DIR := $(ARDUINO_DIR)/variants/standard
SKETCH := armctl_firmware
BUILD := build
MCU := atmega328p
F_CPU := 16000000L
PORT ?= /dev/ttyACM0
FUZZ_BYTES ?= 1000000
BUILD_ID := $(shell git rev-parse --short=8 HEAD 2>/dev/null || date -u +%Y%m%d)

AVR_CC := avr-gcc
AVR_CXX := avr-g++
AVR_COMMON := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
	-Os -g -ffunction-sections -fdata-sections -I$(CORE_DIR) -I$(VARIANT_DIR)
AVR_CFLAGS := $(AVR_COMMON) -std=gnu11
# WString.cpp needs DECIMAL_DIG, which gcc-avr 5.4's float.h only spells __DECIMAL_DIG__.
AVR_CXXFLAGS := $(AVR_COMMON) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics \
	-DDECIMAL_DIG=__DECIMAL_DIG__
OWN_WARNINGS := -Wall -Wextra -Werror
AVR_LDFLAGS := -mmcu=$(MCU) -Os -Wl,--gc-sections

HOST_CC ?= gcc
HOST_CFLAGS := -std=c11 -O1 -g -Wall -Wextra -Werror \
	-fsanitize=address,undefined -fno-sanitize-recover=all -I$(SKETCH)

CORE_SRC := $(wildcard $(CORE_DIR)/*.c $(CORE_DIR)/*.cpp $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_SRC))
SKETCH_C := $(wildcard $(SKETCH)/*.c)
SKETCH_OBJ := $(BUILD)/sketch/$(SKETCH).ino.o $(patsubst $(SKETCH)/%,$(BUILD)/sketch/%.o,$(SKETCH_C))
SKETCH_H := $(wildcard $(SKETCH)/*.h)

ELF := $(BUILD)/$(SKETCH).elf
HEX := $(BUILD)/$(SKETCH).hex

.PHONY: all test size upload clean FORCE

all: $(HEX)

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(@D)
	$(AVR_CXX) $(AVR_CXXFLAGS) -c $< -o $@

$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) -x assembler-with-cpp -c $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	avr-ar rcs $@ $^

# Rewritten only when the id changes, so a new commit rebuilds the one object that embeds it.
$(BUILD)/build_id.txt: FORCE
	@mkdir -p $(@D)
	@echo '$(BUILD_ID)' | cmp -s - $@ || echo '$(BUILD_ID)' > $@

$(BUILD)/sketch/$(SKETCH).ino.o: $(SKETCH)/$(SKETCH).ino $(SKETCH_H) $(BUILD)/build_id.txt
	@mkdir -p $(@D)
	$(AVR_CXX) $(AVR_CXXFLAGS) $(OWN_WARNINGS) -DARMCTL_BUILD_ID='"$(BUILD_ID)"' -x c++ -c $< -o $@

$(BUILD)/sketch/%.c.o: $(SKETCH)/%.c $(SKETCH_H)
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) $(OWN_WARNINGS) -c $< -o $@

$(ELF): $(SKETCH_OBJ) $(BUILD)/core.a
	$(AVR_CC) $(AVR_LDFLAGS) -o $@ $(SKETCH_OBJ) $(BUILD)/core.a -lm

$(HEX): $(ELF)
	avr-objcopy -O ihex -R .eeprom $< $@

size: $(ELF)
	avr-size -C --mcu=$(MCU) $<

$(BUILD)/host/%: tests/%.c $(SKETCH)/armctl_protocol.c $(SKETCH)/armctl_queue.c $(SKETCH_H) tests/test_util.h
	@mkdir -p $(@D)
	$(HOST_CC) $(HOST_CFLAGS) -o $@ $< $(SKETCH)/armctl_protocol.c $(SKETCH)/armctl_queue.c

test: $(BUILD)/host/test_protocol $(BUILD)/host/fuzz_protocol
	$(BUILD)/host/test_protocol protocol/vectors.txt
	$(BUILD)/host/fuzz_protocol $(FUZZ_BYTES)

upload: $(HEX)
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
