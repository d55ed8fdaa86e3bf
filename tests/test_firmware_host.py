"""The firmware's C protocol tests (host gcc, sanitizers) and the Uno build's size budget."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.conftest import ROOT, make

FIRMWARE = ROOT / "firmware"
ELF = FIRMWARE / "build" / "armctl_firmware.elf"
HEX = FIRMWARE / "build" / "armctl_firmware.hex"

UNO_FLASH = 32_256  # 32 KiB less the 512-byte Optiboot bootloader
UNO_RAM = 2_048
STACK_RESERVE = 1_024  # static RAM must leave this much for the stack


def test_host_protocol_and_fuzz_tests_pass() -> None:
    result = make("firmware", "test")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert re.search(r"test_protocol: \d+ vectors and \d+ behaviour tests passed", output), output
    assert "fuzz_protocol: passed" in output, output


@pytest.mark.skipif(shutil.which("avr-gcc") is None, reason="avr-gcc missing: apt-get install gcc-avr")
def test_avr_build_fits_the_uno() -> None:
    result = make("firmware")
    assert result.returncode == 0, result.stdout + result.stderr
    assert HEX.is_file() and HEX.stat().st_mtime >= ELF.stat().st_mtime
    sizes = subprocess.run(["avr-size", "-A", str(ELF)], capture_output=True, text=True, check=True)
    section = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\.(\w+)\s+(\d+)", sizes.stdout, re.MULTILINE)}
    flash = section["text"] + section["data"]
    ram = section["data"] + section["bss"] + section.get("noinit", 0)
    assert flash < UNO_FLASH, f"flash {flash} bytes"
    assert ram <= UNO_RAM - STACK_RESERVE, f"static RAM {ram} bytes"
    symbols = subprocess.run(["avr-nm", "-C", str(ELF)], capture_output=True, text=True, check=True)
    assert "HardwareSerial" not in symbols.stdout, "Arduino Serial linked: it would own the USART"
    assert "Servo" not in symbols.stdout
