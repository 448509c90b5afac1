"""Fixtures of the gateway tests: a real Mosquitto broker per test module (``mqtt_helpers.Broker``).

``make test`` installs mosquitto; without it (outside CI) these tests are skipped, under
``CI=true`` a missing broker is a failure."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from mqtt_helpers import MOSQUITTO, Broker


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    if not Path(MOSQUITTO).exists() or shutil.which("mosquitto_passwd") is None:
        if os.environ.get("CI") == "true":
            pytest.fail("mosquitto is not installed (make test installs it)")
        pytest.skip("mosquitto is not installed (apt-get install mosquitto; make test does)")
    b = Broker(tmp_path_factory.mktemp("mosquitto")).start()
    yield b
    b.stop()
