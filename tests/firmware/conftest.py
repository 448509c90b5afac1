"""Fixtures of the firmware tests: the toolchain (a failure under CI=true, a skip otherwise),
the built firmware and the simavr harness."""

from __future__ import annotations

import os

import pytest

from tclfleet.firmware import build


def _require_toolchain() -> None:
    miss = build.missing_tools()
    if miss:
        msg = "AVR toolchain / simavr missing: " + ", ".join(miss) + " (run `make sysdeps`)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def toolchain() -> None:
    _require_toolchain()


@pytest.fixture(scope="session")
def build_dir(toolchain, tmp_path_factory):
    """A private build directory: concurrent test runs never share objects."""
    return tmp_path_factory.mktemp("firmware-build")


@pytest.fixture(scope="session")
def firmware_elf(build_dir):
    return build.build_firmware(build_dir)


@pytest.fixture(scope="session")
def harness(build_dir):
    return build.build_emulator(build_dir)
