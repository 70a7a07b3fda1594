"""``sungate cloud export``: the cloud's copy laid out as the car's log."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cloud.export import export
from gateway.core.errors import ConfigError
from gateway.mcaplog.reader import iter_messages
from tests.cloud.service import SESSION, VEHICLE, shipped_drive


def test_export_is_the_cars_log_byte_for_byte(tmp_path):
    drive = shipped_drive(tmp_path, 20.0)
    report = export(tmp_path / "cloud", VEHICLE, tmp_path / "out")
    (seg,) = drive.segments
    out = tmp_path / "out" / VEHICLE / SESSION / seg.name
    assert out.read_bytes() == seg.read_bytes()
    assert report.to_json_obj()["sealed"] == 1 and not list(out.parent.glob("*.part"))
    assert sum(1 for _ in iter_messages(out)) == len(drive.records)


def test_export_command_and_its_refusals(tmp_path):
    shipped_drive(tmp_path, 5.0)
    cmd = [sys.executable, "-m", "gateway.cli", "cloud", "export"]
    res = subprocess.run([*cmd, VEHICLE, str(tmp_path / "out"), "--data",
                          str(tmp_path / "cloud")], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["segments"] == 1
    res = subprocess.run([*cmd, "ghost", str(tmp_path / "o2"), "--data",
                          str(tmp_path / "cloud")], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 2 and "ghost" in res.stderr
    with pytest.raises(ConfigError, match="not a receiver"):
        export(tmp_path / "nowhere", VEHICLE, tmp_path / "o3")
    with pytest.raises(ConfigError, match="vehicle id"):
        export(tmp_path / "cloud", "../etc", tmp_path / "o4")
