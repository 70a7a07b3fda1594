"""The pytest plugin as another project uses it: the examples of
docs/TESTING_WITH_EMULATORS.md, written to a folder of their own and run by pytest in a
subprocess with only the installed package (no conftest, no repository on the path)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.cli.pytest_plugin import parse_fault, start_car

pytestmark = pytest.mark.integration

DOC = Path(__file__).resolve().parents[2] / "docs" / "TESTING_WITH_EMULATORS.md"


def _examples() -> dict[str, str]:
    """{file name: code} of the doc's python blocks (each starts with '# test_x.py')."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    out = {}
    for block in blocks:
        name = re.match(r"# (test_\w+\.py)", block)
        assert name, block[:60]
        out[name.group(1)] = block
    return out


def test_the_documented_examples_run_as_an_outside_project(tmp_path: Path):
    examples = _examples()
    assert set(examples) == {"test_imu.py", "test_gps.py", "test_motor.py", "test_daq.py",
                             "test_replay.py"}
    for name, code in examples.items():
        (tmp_path / name).write_text(code)
    n_tests = sum(code.count("\ndef test_") for code in examples.values())
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(tmp_path)], cwd=tmp_path, capture_output=True, text=True,
                         timeout=240, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert f"{n_tests} passed" in res.stdout


def test_a_car_ends_cleanly_and_bad_requests_say_why(tmp_path: Path):
    car = start_car(tmp_path / "car", devices=["nmea"], speedup=2)
    assert set(car.ports) == {"nmea"} and car.can_channel is None
    assert car.truth()["consumed_kwh"] >= 0.0
    with pytest.raises(ValueError, match="no emulated 'can'"):
        car.inject("can:stall@0+1")
    car.stop()
    assert not Path(car.ports["nmea"]).exists()  # unplugged
    with pytest.raises(ValueError, match="unknown devices"):
        start_car(tmp_path / "x", devices=["lidar"])
    with pytest.raises(ValueError, match="expected DEVICE:KIND"):
        parse_fault("stall@1+2")


def test_the_fixture_replays_a_capture_onto_a_port(sungate_emulators, shared_data):
    import serial

    capture = shared_data / "nmea" / "bu353s4.log"
    car = sungate_emulators(devices=["nmea"], replay={"nmea": capture}, replay_speed=20)
    lines = []
    with serial.Serial(car.ports["nmea"], 38400, timeout=0.5) as port:
        while len(lines) < 20:
            line = port.readline()
            assert line, "the replay went silent"
            lines.append(line.strip())
    recorded = [ln.strip() for ln in capture.read_bytes().splitlines()]
    # the first line may be cut by the open; the rest is a contiguous run of the capture
    # (found by its whole run: some sentences, a GSA in a fix that holds, repeat verbatim)
    run = lines[1:]
    assert any(recorded[i:i + len(run)] == run for i in range(len(recorded))), run
