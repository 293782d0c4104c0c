#!/usr/bin/env bash
# Compile twotank_rig.ino for the Arduino Mega 2560 with the AVR toolchain, as the Arduino IDE
# (1.8.x, platform.txt of arduino-core-avr) does, without the IDE: core -> core.a, sketch -> .elf,
# .hex for avrdude, and the flash/RAM use. The sketch gets -Wall -Wextra -Werror: a warning fails
# the build (WERROR=0 to only print them); the core is not ours and is compiled with -w.
#
# Toolchain (Debian): apt-get install gcc-avr binutils-avr avr-libc arduino-core-avr
# Environment:
#   AVR_BIN      folder of avr-gcc/avr-g++ (default: found on PATH)
#   ARDUINO_AVR  the Arduino AVR core, holding cores/arduino and variants/mega
#                (default: /usr/share/arduino/hardware/arduino/avr)
#   BUILD_DIR    output folder, outside the repo (default: ${TMPDIR:-/tmp}/twotank_rig-build)
#   LTO=0        without link-time optimisation (the IDE links with -flto)
# Flash it with: avrdude -p atmega2560 -c wiring -P /dev/ttyACM0 -b 115200 -D -U flash:w:BUILD_DIR/twotank_rig.hex:i
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
sketch="$here/twotank_rig/twotank_rig.ino"
core_root=${ARDUINO_AVR:-/usr/share/arduino/hardware/arduino/avr}
out=${BUILD_DIR:-${TMPDIR:-/tmp}/twotank_rig-build}
bin=${AVR_BIN:+$AVR_BIN/}
install_hint="install it with: apt-get install gcc-avr binutils-avr avr-libc arduino-core-avr"

die() { echo "build.sh: $*" >&2; exit 1; }
for tool in avr-gcc avr-g++ avr-gcc-ar avr-objcopy avr-size; do
  command -v "$bin$tool" >/dev/null || die "$bin$tool not found (AVR_BIN=${AVR_BIN:-unset}); $install_hint"
done
echo '#include <avr/io.h>' | "${bin}avr-gcc" -mmcu=atmega2560 -E -x c - >/dev/null 2>&1 ||
  die "avr-libc headers not found for ${bin}avr-gcc; $install_hint"
[ -f "$core_root/cores/arduino/Arduino.h" ] && [ -f "$core_root/variants/mega/pins_arduino.h" ] ||
  die "no Arduino AVR core at ARDUINO_AVR=$core_root (cores/arduino, variants/mega); $install_hint"
repo=$(git -C "$here" rev-parse --show-toplevel 2>/dev/null || true)
case "$out" in "${repo:-/nonexistent}"/*) die "BUILD_DIR=$out is inside the repo $repo: pick one outside it";; esac

lto=(-flto); [ "${LTO:-1}" = 0 ] && lto=()
warn=(-Wall -Wextra -Werror); [ "${WERROR:-1}" = 0 ] && warn=(-Wall -Wextra)
# boards.txt mega/atmega2560 + platform.txt recipes; -DARDUINO=10819 is IDE 1.8.19
common=(-mmcu=atmega2560 -DF_CPU=16000000L -DARDUINO=10819 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR
        -I"$core_root/cores/arduino" -I"$core_root/variants/mega")
cflags=(-c -g -Os -std=gnu11 -ffunction-sections -fdata-sections "${lto[@]}")
# DECIMAL_DIG: the core's WString.cpp needs it, and gcc < 7 (Debian's avr-gcc 5.4) defines it
# in <float.h> for C only; gcc >= 7 defines it for C++11 the same way.
cxxflags=(-c -g -Os -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -ffunction-sections
          -fdata-sections "${lto[@]}" -DDECIMAL_DIG=__DECIMAL_DIG__)

rm -rf "$out" && mkdir -p "$out/core"
for src in "$core_root"/cores/arduino/*.{c,cpp,S}; do
  obj="$out/core/$(basename "$src").o"
  case "$src" in
    *.c)   "${bin}avr-gcc" "${cflags[@]}" -w "${common[@]}" "$src" -o "$obj" ;;
    *.cpp) "${bin}avr-g++" "${cxxflags[@]}" -w "${common[@]}" "$src" -o "$obj" ;;
    *.S)   "${bin}avr-gcc" -c -g -x assembler-with-cpp "${lto[@]}" "${common[@]}" "$src" -o "$obj" ;;
  esac
done
"${bin}avr-gcc-ar" rcs "$out/core.a" "$out"/core/*.o

# The IDE's .ino -> .cpp step: Arduino.h first, #line so that messages name the .ino. It also adds
# prototypes (ctags); this script does not, so the sketch defines each function before its use.
{ echo '#include <Arduino.h>'; echo "#line 1 \"$sketch\""; cat "$sketch"; } > "$out/twotank_rig.ino.cpp"
"${bin}avr-g++" "${cxxflags[@]}" "${warn[@]}" "${common[@]}" "$out/twotank_rig.ino.cpp" -o "$out/twotank_rig.ino.o"
"${bin}avr-gcc" -Os -g "${lto[@]}" -fuse-linker-plugin "${warn[@]}" -Wl,--gc-sections -mmcu=atmega2560 \
  -o "$out/twotank_rig.elf" "$out/twotank_rig.ino.o" "$out/core.a" -lm
"${bin}avr-objcopy" -O ihex -R .eeprom "$out/twotank_rig.elf" "$out/twotank_rig.hex"

# platform.txt's size regexes: flash = .text + .data, RAM = .data + .bss + .noinit;
# limits from boards.txt (flash less the 8 KiB bootloader) and the 8 KiB of SRAM.
"${bin}avr-size" -A "$out/twotank_rig.elf" | awk -v elf="$out/twotank_rig.elf" '
  $1 == ".text" || $1 == ".data" { flash += $2 }
  $1 == ".data" || $1 == ".bss" || $1 == ".noinit" { ram += $2 }
  END {
    printf "%s: flash %d of 253952 bytes (%.1f %%), RAM %d of 8192 bytes (%.1f %%)\n",
           elf, flash, 100 * flash / 253952, ram, 100 * ram / 8192
    if (flash > 253952 || ram > 8192) { print "build.sh: the sketch does not fit the ATmega2560" > "/dev/stderr"; exit 1 }
  }'
