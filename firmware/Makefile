# Offline build of the Uno firmware with Debian's avr-gcc and Arduino core — the same sources
# and flags `pio run -e uno` builds (src/, lib/tclcore/, framework-arduino-avr core + variant).
#
#   make            build/firmware.elf, .hex and the size report (build/size.txt)
#   make host-test  build and run the host unit tests of lib/tclcore (g++, float and double)
#   make emu        build the simavr harness build/tclemu
#   make sysdeps    install the Debian packages if missing (all and emu do it first)
SHELL := /bin/bash
ARDUINO_DIR ?= /usr/share/arduino/hardware/arduino/avr
CORE := $(ARDUINO_DIR)/cores/arduino
VARIANT := $(ARDUINO_DIR)/variants/standard
BUILD ?= build
MCU := atmega328p
F_CPU := 16000000L
CC := avr-gcc
CXX := avr-g++
APT_PKGS := gcc-avr avr-libc binutils-avr arduino-core-avr simavr libsimavr-dev

DEFS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
        -DDECIMAL_DIG=__DECIMAL_DIG__
INCS := -I$(CORE) -I$(VARIANT) -Ilib/tclcore -Isrc
CFLAGS := -g -Os -w -std=gnu11 -ffunction-sections -fdata-sections -flto -fno-fat-lto-objects $(DEFS) $(INCS)
CXXFLAGS := -g -Os -std=gnu++11 -fpermissive -fno-exceptions -ffunction-sections -fdata-sections \
            -fno-threadsafe-statics -Wno-error=narrowing -flto $(DEFS) $(INCS)
ASFLAGS := -g -x assembler-with-cpp -flto $(DEFS) $(INCS)
LDFLAGS := -w -Os -g -flto -fuse-linker-plugin -Wl,--gc-sections -mmcu=$(MCU)

CORE_C := $(wildcard $(CORE)/*.c)
CORE_CPP := $(wildcard $(CORE)/*.cpp)
CORE_S := $(wildcard $(CORE)/*.S)
CORE_OBJS := $(patsubst $(CORE)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))
APP_SRCS ?= src/main.cpp
APP_OBJS := $(patsubst %,$(BUILD)/app/%.o,$(APP_SRCS))
HEADERS := $(wildcard lib/tclcore/*.h src/*.h)

.PHONY: all host-test emu sysdeps clean
all: sysdeps $(BUILD)/firmware.hex $(BUILD)/size.txt

sysdeps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing:$$missing"; SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $$missing; \
	fi

$(BUILD)/core/%.c.o: $(CORE)/%.c
	@mkdir -p $(@D); $(CC) -c $(CFLAGS) $< -o $@
$(BUILD)/core/%.cpp.o: $(CORE)/%.cpp
	@mkdir -p $(@D); $(CXX) -c -w $(CXXFLAGS) $< -o $@
$(BUILD)/core/%.S.o: $(CORE)/%.S
	@mkdir -p $(@D); $(CC) -c $(ASFLAGS) $< -o $@
$(BUILD)/core.a: $(CORE_OBJS)
	@rm -f $@; avr-gcc-ar rcs $@ $^
$(BUILD)/app/%.cpp.o: %.cpp $(HEADERS)
	@mkdir -p $(@D); $(CXX) -c -Wall -Wextra $(CXXFLAGS) $(APP_DEFS) $< -o $@

$(BUILD)/firmware.elf: $(APP_OBJS) $(BUILD)/core.a
	$(CC) $(LDFLAGS) -o $@ $(APP_OBJS) $(BUILD)/core.a -lm
$(BUILD)/firmware.hex: $(BUILD)/firmware.elf
	avr-objcopy -O ihex -R .eeprom $< $@
$(BUILD)/size.txt: $(BUILD)/firmware.elf
	avr-size -A $< > $@; avr-size --format=avr --mcu=$(MCU) $< >> $@ 2>/dev/null || avr-size $< >> $@

host-test: $(BUILD)/host/test_core_float $(BUILD)/host/test_core_double
	$(BUILD)/host/test_core_float && $(BUILD)/host/test_core_double
$(BUILD)/host/test_core_%: test/test_core/test_main.cpp $(HEADERS)
	@mkdir -p $(@D); g++ -std=c++11 -O2 -Wall -Wextra -Werror -DTCL_REAL=$* -Ilib/tclcore $< -o $@
$(BUILD)/host/golden_%: test/golden_host/golden_main.cpp $(HEADERS)
	@mkdir -p $(@D); g++ -std=c++11 -O2 -Wall -Wextra -Werror -DTCL_REAL=$* -Ilib/tclcore $< -o $@

emu: sysdeps $(BUILD)/tclemu
$(BUILD)/tclemu: emu/tclemu.c
	@mkdir -p $(@D); gcc -O2 -Wall -I/usr/include/simavr $< -o $@ -lsimavrparts -lsimavr -lpthread -lutil

clean:
	rm -rf $(BUILD)
