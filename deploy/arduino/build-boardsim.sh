#!/usr/bin/env bash
# Build the board simulator (boardsim/twotank_boardsim.c): the firmware's .elf in simavr as an
# ATmega2560 at 16 MHz, UART0 on a pty, ADC0/ADC1 and pin 9 over stdin/stdout to the plant process
# (agents/hardware/boardsim.py; `twotank emulate-rig --firmware ELF`, deploy/rig-firmware.toml).
#
# Toolchain (Debian): apt-get install gcc pkg-config simavr libsimavr-dev libsimavrparts1 libelf-dev
# Environment:
#   CC         the host C compiler (default: cc)
#   BUILD_DIR  output folder, outside the repo (default: ${TMPDIR:-/tmp}/twotank_boardsim-build)
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
src="$here/boardsim/twotank_boardsim.c"
out=${BUILD_DIR:-${TMPDIR:-/tmp}/twotank_boardsim-build}
cc=${CC:-cc}
install_hint="install it with: apt-get install gcc pkg-config simavr libsimavr-dev libsimavrparts1 libelf-dev"

die() { echo "build-boardsim.sh: $*" >&2; exit 1; }
command -v "$cc" >/dev/null || die "C compiler $cc not found; $install_hint"
command -v pkg-config >/dev/null || die "pkg-config not found; $install_hint"
pkg-config --exists simavr || die "libsimavr (simavr.pc) not found; $install_hint"
repo=$(git -C "$here" rev-parse --show-toplevel 2>/dev/null || true)
case "$out" in "${repo:-/nonexistent}"/*) die "BUILD_DIR=$out is inside the repo $repo: pick one outside it";; esac

mkdir -p "$out"
# Build beside the target and rename: a harness already running (or starting) never sees half a file.
tmp="$out/.twotank_boardsim.$$"
trap 'rm -f "$tmp"' EXIT
# shellcheck disable=SC2046  # pkg-config prints several words on purpose
"$cc" -std=gnu11 -O2 -g -Wall -Wextra -Werror $(pkg-config --cflags simavr) "$src" -o "$tmp" \
  $(pkg-config --libs simavr) -lelf -lutil -lpthread
mv -f "$tmp" "$out/twotank_boardsim"
echo "$out/twotank_boardsim"
