"""The firmware core's figures: CPU per X2 second of framing + encoding (host, and rv32imc
instructions under QEMU), bytes on the wire per node per second, framing latency, buffer RAM
and the Wi-Fi outage it covers, and the core's code size at -Os for rv32imc.

python benchmarks/firmware_framing.py   (builds build/firmware with CMake first)

The scenario (firmware/esp32/test/bench_scenario.h): an X2 at 6 Hz in real time, each
packet handed over by the UART driver as it ends, the flush timer served on time.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BUILD = REPO / "build" / "firmware"


def main() -> int:
    subprocess.run(
        ["cmake", "-S", str(REPO / "firmware/esp32/test"), "-B", str(BUILD), "-G", "Ninja"],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    subprocess.run(["cmake", "--build", str(BUILD)], check=True, stdout=subprocess.DEVNULL)
    print("== host (x86-64, -O2)")
    subprocess.run([str(BUILD / "x2node_bench")], check=True)
    elf = BUILD / "x2node_rv32.elf"
    qemu = shutil.which("qemu-system-riscv32")
    size = shutil.which("riscv64-unknown-elf-size")
    if qemu is None or size is None or not elf.exists():
        print("(no RISC-V toolchain or QEMU: rv32imc figures skipped)")
        return 0
    print("== rv32imc (ESP32-C3 ISA, -Os, QEMU with -icount: exact instruction counts)")
    subprocess.run(
        [
            qemu,
            *("-machine", "virt", "-nographic", "-bios", "none", "-icount", "shift=0"),
            *("-kernel", str(elf), "-semihosting-config", "enable=on,target=native"),
        ],
        check=True,
    )
    print("== rv32imc core size at -Os (bytes; bss 0: every buffer belongs to the caller)")
    objs = sorted(str(p) for p in BUILD.glob("rv32_core_*.o"))
    subprocess.run([size, "-t", *objs], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
