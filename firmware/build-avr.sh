#!/usr/bin/env bash
# Builds the PTA bridge sketch (firmware/pta_bridge/pta_bridge.ino) for the
# board it runs on, an Arduino Uno (ATmega328P, 16 MHz), the way the Arduino
# IDE does: the Arduino AVR core compiled into core.a and the sketch with
# the flags of the core's platform.txt, linked with LTO and --gc-sections.
# Then it holds the ELF to the board's flash and RAM with avr-size, shows
# that this check fails one byte past each limit, and boots the ELF in
# simavr to talk to it over its UART (firmware/simavr/pta_bridge_sim.c).
#
#   bash firmware/build-avr.sh [--out DIR] [--no-sim]
#
# Needs Debian's gcc-avr, binutils-avr, avr-libc and arduino-core-avr (the
# Arduino AVR core 1.8.7, in /usr/share/arduino or $ARDUINO_AVR_CORE); the
# simavr check also needs libsimavr-dev and a host C compiler. scripts/test
# installs them. Outputs (ELF, HEX, map) go to --out, by default
# firmware/build/ (ignored by git).
#
# Limits, from the core's boards.txt (uno.upload.maximum_size and
# uno.upload.maximum_data_size):
#   flash  .text + .data            <= 32,256 B (32 KiB less Optiboot's 512 B)
#   RAM    .data + .bss + .noinit   <= 2,048 B - STACK_RESERVE
# STACK_RESERVE is 512 B: the stack shares the 2 KiB with the static data
# and nothing guards it at run time. The simavr run paints the free RAM,
# drives every reply path of the protocol (the deepest is an ERR from
# execute(): loop -> handleLine -> execute -> sendError -> sendFrame ->
# snprintf -> vfprintf, with two 48 B bodies and the 104 B frame on the
# stack), measures the stack's high-water mark (324 B with gcc-avr 5.4 and
# core 1.8.7) and fails past the reserve. 512 B covers that, an interrupt
# frame landing at the deepest point (the core's ISRs do not nest; the
# largest, USART_UDRE, takes 19 B: its return address, 15 registers and
# one call, by avr-objdump) and about 170 B to spare.
# FLASH_LIMIT, RAM_LIMIT and STACK_RESERVE in the environment override the
# limits, e.g. FLASH_LIMIT=1000 bash firmware/build-avr.sh exits 1.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"

out="$here/build"
run_sim=1
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --no-sim) run_sim=0; shift ;;
    -h|--help) sed -n '2,31p' "$0"; exit 0 ;;
    *) echo "build-avr.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done

FLASH_LIMIT="${FLASH_LIMIT:-32256}"
STACK_RESERVE="${STACK_RESERVE:-512}"
RAM_LIMIT="${RAM_LIMIT:-$((2048 - STACK_RESERVE))}"

core_root="${ARDUINO_AVR_CORE:-/usr/share/arduino/hardware/arduino/avr}"
core="$core_root/cores/arduino"
variant="$core_root/variants/standard"

missing=()
for tool in avr-gcc avr-g++ avr-gcc-ar avr-objcopy avr-size; do
  command -v "$tool" >/dev/null || missing+=("$tool")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "build-avr.sh: ${missing[*]} not found: apt-get install gcc-avr binutils-avr avr-libc" >&2
  exit 1
fi
if [ ! -f "$core/Arduino.h" ] || [ ! -f "$variant/pins_arduino.h" ]; then
  echo "build-avr.sh: no Arduino AVR core at $core_root: apt-get install arduino-core-avr, or set ARDUINO_AVR_CORE" >&2
  exit 1
fi

# The Uno's board definition (boards.txt) and the core's compile recipes
# (platform.txt), with the IDE's default warning level for the core (-w)
# and every warning as an error for the sketch.
mcu=(-mmcu=atmega328p -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR)
includes=(-I"$core" -I"$variant")
cflags=(-c -g -Os -std=gnu11 -ffunction-sections -fdata-sections -MMD -flto -fno-fat-lto-objects)
cxxflags=(-c -g -Os -std=gnu++11 -fpermissive -fno-exceptions -ffunction-sections -fdata-sections
  -fno-threadsafe-statics -Wno-error=narrowing -MMD -flto)
sflags=(-c -g -x assembler-with-cpp -flto -MMD)
# gcc-avr 5.4's <float.h> defines DECIMAL_DIG for C99 but not for C++, and
# the core's WString.cpp uses it; define it as <float.h> does for C
# (__DECIMAL_DIG__, 9 on the AVR, whose double and long double are 32-bit).
core_fix=(-DDECIMAL_DIG=__DECIMAL_DIG__)

# Only what this script writes is removed: --out may name any folder.
rm -rf "$out/core" "$out/sketch"
rm -f "$out"/core.a "$out"/pta_bridge.{elf,hex,map} "$out"/pta_bridge_sim "$out"/selftest-*.txt
mkdir -p "$out/core" "$out/sketch"

core_version=$(sed -n 's/^version=//p' "$core_root/platform.txt" 2>/dev/null || true)
echo "== AVR build for the Uno: Arduino AVR core ${core_version:-(unknown version)} from $core_root, $(avr-gcc --version | head -n 1)"
for src in "$core"/*.c "$core"/*.cpp "$core"/*.S; do
  [ -e "$src" ] || continue
  obj="$out/core/$(basename "$src").o"
  case "$src" in
    *.c) avr-gcc "${cflags[@]}" -w "${mcu[@]}" "${includes[@]}" "$src" -o "$obj" ;;
    *.cpp) avr-g++ "${cxxflags[@]}" -w "${mcu[@]}" "${core_fix[@]}" "${includes[@]}" "$src" -o "$obj" ;;
    *.S) avr-gcc "${sflags[@]}" "${mcu[@]}" "${includes[@]}" "$src" -o "$obj" ;;
  esac
  avr-gcc-ar rcs "$out/core.a" "$obj"
done

# The IDE turns the sketch into C++ by putting #include <Arduino.h> before
# it (and prototypes, which this sketch does not need: it defines every
# function before its first use, as the host build needs too).
sketch="$here/pta_bridge/pta_bridge.ino"
{
  echo '#include <Arduino.h>'
  echo "#line 1 \"$sketch\""
  cat "$sketch"
} >"$out/sketch/pta_bridge.ino.cpp"
avr-g++ "${cxxflags[@]}" -Wall -Wextra -Werror "${mcu[@]}" "${includes[@]}" \
  "$out/sketch/pta_bridge.ino.cpp" -o "$out/sketch/pta_bridge.ino.cpp.o"

avr-gcc -w -Os -g -flto -fuse-linker-plugin -Wl,--gc-sections -mmcu=atmega328p \
  -Wl,-Map="$out/pta_bridge.map" -o "$out/pta_bridge.elf" \
  "$out/sketch/pta_bridge.ino.cpp.o" "$out/core.a" -L"$out" -lm
avr-objcopy -O ihex -R .eeprom "$out/pta_bridge.elf" "$out/pta_bridge.hex"
echo "linked $out/pta_bridge.elf and $out/pta_bridge.hex"

# Prints the section sizes and the two sums; fails when one is past its
# limit. Sections as the IDE counts them (platform.txt's recipe.size.regex).
section() { avr-size -A "$1" | awk -v s="$2" '$1 == s { print $2; found = 1 } END { if (!found) print 0 }'; }
check_sizes() {
  local elf="$1" flash_limit="$2" ram_limit="$3"
  local text data bss noinit flash ram ok=0
  text=$(section "$elf" .text)
  data=$(section "$elf" .data)
  bss=$(section "$elf" .bss)
  noinit=$(section "$elf" .noinit)
  flash=$((text + data))
  ram=$((data + bss + noinit))
  echo "flash: .text $text + .data $data = $flash B of $flash_limit B"
  echo "RAM:   .data $data + .bss $bss + .noinit $noinit = $ram B of $ram_limit B" \
    "(2,048 B less a $((2048 - ram_limit)) B stack reserve)"
  if [ "$flash" -gt "$flash_limit" ]; then
    echo "FAIL: the firmware needs $flash B of flash, more than the limit of $flash_limit B (the Uno has 32,256 B beside its bootloader): make the sketch smaller"
    ok=1
  fi
  if [ "$ram" -gt "$ram_limit" ]; then
    echo "FAIL: the firmware's static data takes $ram B of RAM, more than $ram_limit B (2,048 B less the stack reserve): shrink its buffers or tables (PROGMEM)"
    ok=1
  fi
  return "$ok"
}

echo "== size check (avr-size -A)"
check_sizes "$out/pta_bridge.elf" "$FLASH_LIMIT" "$RAM_LIMIT"

# The check must be able to fire: one byte below each measured size fails it.
flash_now=$(($(section "$out/pta_bridge.elf" .text) + $(section "$out/pta_bridge.elf" .data)))
ram_now=$(($(section "$out/pta_bridge.elf" .data) + $(section "$out/pta_bridge.elf" .bss) + $(section "$out/pta_bridge.elf" .noinit)))
echo "== size check self-test (limits one byte below this build's sizes must fail it)"
if check_sizes "$out/pta_bridge.elf" $((flash_now - 1)) "$RAM_LIMIT" >"$out/selftest-flash.txt"; then
  cat "$out/selftest-flash.txt"
  echo "FAIL: the size check passed a flash limit of $((flash_now - 1)) B for a $flash_now B firmware"
  exit 1
fi
grep '^FAIL: the firmware needs' "$out/selftest-flash.txt" | sed 's/^/  as it must: /'
if check_sizes "$out/pta_bridge.elf" "$FLASH_LIMIT" $((ram_now - 1)) >"$out/selftest-ram.txt"; then
  cat "$out/selftest-ram.txt"
  echo "FAIL: the size check passed a RAM limit of $((ram_now - 1)) B for $ram_now B of static data"
  exit 1
fi
grep "^FAIL: the firmware's static data" "$out/selftest-ram.txt" | sed 's/^/  as it must: /'
echo "ok: the size check fires at one byte past either limit"

if [ "$run_sim" = 0 ]; then
  echo "SKIPPED simavr check (--no-sim)"
  exit 0
fi
# Debian's simavr.pc requires libelf.pc, which only libelf-dev ships, so
# the flags are given here: the headers' folder and the shared library.
simavr_include="${SIMAVR_INCLUDE:-/usr/include/simavr}"
if [ ! -f "$simavr_include/sim_avr.h" ]; then
  echo "build-avr.sh: simavr's headers not found in $simavr_include: apt-get install libsimavr-dev, or pass --no-sim" >&2
  exit 1
fi
echo "== simavr: boot the ELF as an ATmega328P at 16 MHz and talk to it on UART0"
cc -std=c11 -O2 -Wall -Wextra -Werror -I"$simavr_include" -o "$out/pta_bridge_sim" \
  "$here/simavr/pta_bridge_sim.c" -lsimavr
# _end: the end of .data, .bss and .noinit (the linker script's heap
# start), as a data-space address (avr-nm shows it at 0x800000 + address).
heap_start=$(avr-nm "$out/pta_bridge.elf" | awk '$3 == "_end" { print "0x" substr($1, length($1) - 3) }')
if [ -z "$heap_start" ]; then
  echo "build-avr.sh: no _end symbol in $out/pta_bridge.elf: cannot measure the stack (is this avr-libc's linker script?)" >&2
  exit 1
fi
"$out/pta_bridge_sim" --heap-start "$heap_start" --stack-reserve "$STACK_RESERVE" "$out/pta_bridge.elf"

# The simulator's checks must be able to fire too. The same ELF on a chip
# clocked at 8 MHz (what a build for the wrong F_CPU does to the timing)
# runs millis() at half speed, so the 300 ms watchdog comes at 600 ms; and
# a 64 B stack reserve is less than the stack the run takes.
echo "== simavr self-test (the ELF on an 8 MHz chip must fail the watchdog timing)"
if "$out/pta_bridge_sim" --mhz 8 "$out/pta_bridge.elf" >"$out/selftest-sim-clock.txt" 2>&1; then
  cat "$out/selftest-sim-clock.txt"
  echo "FAIL: the simavr check passed the firmware on a chip at the wrong clock"
  exit 1
fi
grep "^FAIL: .*'0 EVT WATCHDOG'" "$out/selftest-sim-clock.txt" | sed 's/^/  as it must: /'
echo "== simavr self-test (a 64 B stack reserve must fail the stack check)"
if "$out/pta_bridge_sim" --heap-start "$heap_start" --stack-reserve 64 "$out/pta_bridge.elf" \
  >"$out/selftest-sim-stack.txt" 2>&1; then
  cat "$out/selftest-sim-stack.txt"
  echo "FAIL: the simavr check passed a 64 B stack reserve"
  exit 1
fi
grep '^FAIL: the stack took' "$out/selftest-sim-stack.txt" | sed 's/^/  as it must: /'
echo "ok: the simavr checks fire on a wrong clock and on a too small stack reserve"
