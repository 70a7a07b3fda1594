"""``sungate twin replay|simulate|fit`` and the twin sink on the gateway's Bus."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from firmware_mocks.plant import VehiclePlant
from firmware_mocks.plant_records import plant_records
from firmware_mocks.scenario import load_scenario
from gateway.cli.twin import configure_parser, read_records, replay
from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.mcaplog.sink import McapSink
from gateway.runtime.twin_sink import TwinSink, load_twin_model
from tests.cli_run import run_subcommand
from tests.fake_time import FakeTime
from twin_runtime.model import TwinModel, save_model
from twin_runtime.twin import Twin

DRIVE_S = 600.0


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Parse like ``sungate twin ...`` and call the chosen func(args)."""
    return run_subcommand(configure_parser, "sungate twin", capsys, *argv)


def _log_drive(data: Path, scenario: str, seconds: float,
               metadata: dict[str, str] | None = None) -> Path:
    """``seconds`` of a scenario's records, logged as the gateway's McapSink would."""
    plant = VehiclePlant(load_scenario(scenario))
    ft = FakeTime(utc0_ns=plant.start_utc_ns)
    clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
    sink = McapSink(data, "car1", "20261213T201500Z-ab12", clock=clock, fsync=False,
                    metadata=metadata or {})
    sink.start()
    for topic, t_ns, d in plant_records(plant, seconds, seed=5):
        while clock.now_ns() < t_ns:
            ft.advance(1.0)
            sink.tick()
        sink.handle(Record(topic, t_ns, d))
    sink.stop()
    return data / "car1"


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ten minutes of the paper run, as the gateway would have logged its records."""
    return _log_drive(tmp_path_factory.mktemp("data"), "paper-track-40kmh", DRIVE_S)


def test_replay_prints_measured_vs_twin_and_writes_json(
        capsys: pytest.CaptureFixture[str], drive: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay.json"
    status, text, err = run(capsys, "replay", str(drive), "--json", str(out))
    assert status == 0, err
    res = json.loads(out.read_text())
    e = res["energy"]
    # Ten minutes at ~2.1 kW: about 0.35 kWh drawn; the twin within a few percent.
    assert 0.25 < e["measured_consumed_kwh"] < 0.45
    assert abs(e["consumed_error_pct"]) < 3.0 and abs(e["solar_error_pct"]) < 3.0
    assert res["after"]["from_s"] == 300 and abs(res["after"]["consumed_error_pct"]) < 3.0
    assert res["records_in"] > 10_000 and res["records_out"] > 2 * DRIVE_S * 0.9
    assert "twin" in text and "after 300 s" in text


def test_replay_equals_the_twin_fed_directly(drive: Path) -> None:
    files = sorted(drive.rglob("seg-*.mcap"))
    a = replay(Twin(), read_records(files, Twin().input_topics))["energy"]
    direct = Twin()
    for rec in read_records(files):
        direct.on_record(*rec)
    b = direct.energy()
    assert a["twin_consumed_kwh"] == pytest.approx(b["twin_consumed_kwh"], rel=1e-12)
    assert a["measured_solar_kwh"] == pytest.approx(b["measured_solar_kwh"], rel=1e-12)


def test_fit_writes_a_model_that_replay_and_the_gateway_load(
        capsys: pytest.CaptureFixture[str], drive: Path, tmp_path: Path) -> None:
    model = tmp_path / "model.json"
    status, _, err = run(capsys, "fit", str(drive), "-o", str(model), "--kt", "1.2",
                            "--json", str(tmp_path / "fit.json"))
    assert status == 0, err
    metrics = json.loads((tmp_path / "fit.json").read_text())
    assert metrics["motor_map"] == "fitted" and "persistence_rmse_mv" in metrics
    loaded = load_twin_model(model)
    assert loaded.model_id.startswith("fit-")
    status, _, err = run(capsys, "replay", str(drive), "--model", str(model), "--json",
                         str(tmp_path / "r.json"))
    assert status == 0, err
    assert json.loads((tmp_path / "r.json").read_text())["model_id"] == loaded.model_id


def test_simulate_forward_on_the_paper_scenario(capsys: pytest.CaptureFixture[str],
                                                tmp_path: Path) -> None:
    out = tmp_path / "sim.json"
    status, text, err = run(capsys, "simulate", "--duration", "600", "--json", str(out))
    assert status == 0, err
    res = json.loads(out.read_text())
    assert res["twin"]["consumed_kwh"] > 0.2 and res["twin"]["solar_kwh"] > 0.05
    assert res["plant"]["consumed_kwh"] == pytest.approx(res["twin"]["consumed_kwh"], rel=0.3)
    assert "paper measured" in text and "twin forward" in text


def test_bad_input_is_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, err = run(capsys, "replay", str(tmp_path / "missing"))
    assert status == 2 and "missing" in err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    status, _, err = run(capsys, "replay", str(tmp_path), "--model", str(bad))
    assert status == 2
    status, _, err = run(capsys, "simulate", "--scenario", "nowhere")
    assert status == 2 and "nowhere" in err
    status, _, err = run(capsys, "fit", str(tmp_path / "missing"), "-o", str(tmp_path / "m"))
    assert status == 2


def test_twin_sink_publishes_and_hot_swaps_without_losing_its_account() -> None:
    published: list[Record] = []
    lock = threading.Lock()

    def publish(r: Record) -> None:
        with lock:
            published.append(r)

    sink = TwinSink(Twin(), publish, lambda: 0)
    sink.start()
    assert [r.topic for r in published] == ["/twin/model"]
    plant = VehiclePlant(load_scenario("paper-track-40kmh"))
    records = list(plant_records(plant, 240.0, seed=2))
    half = len(records) // 2
    for topic, t_ns, d in records[:half]:
        sink.handle(Record(topic, t_ns, d))
    before = sink.energy()
    new = TwinModel.from_bytes(load_twin_model(None).to_bytes()).with_id("pushed-1")
    answer = sink.swap_model(new)
    assert answer["model_id"] == "pushed-1" and len(answer["sha256"]) == 64
    for topic, t_ns, d in records[half:]:
        sink.handle(Record(topic, t_ns, d))
    after = sink.energy()
    assert after["measured_consumed_kwh"] > before["measured_consumed_kwh"] > 0
    swaps = [r for r in published if r.topic == "/twin/model" and r.data["reason"] == "swapped"]
    assert len(swaps) == 1 and swaps[0].data["model_id"] == "pushed-1"
    assert sink.twin.model.model_id == "pushed-1"
    topics = {r.topic for r in published}
    assert {"/twin/state", "/twin/energy"} <= topics
    assert sink.status()["swaps"] == 1


def test_a_model_file_round_trips_through_save(tmp_path: Path) -> None:
    m = load_twin_model(None)
    save_model(m, tmp_path / "m.json")
    assert load_twin_model(tmp_path / "m.json").to_bytes() == m.to_bytes()


def test_the_sink_merges_its_streams_into_measurement_order() -> None:
    plant = VehiclePlant(load_scenario("paper-track-40kmh"))
    records = list(plant_records(plant, 180.0, seed=4))
    # Arrival order: the DAQ topics seconds late (a busy host), GPS and IMU on time.
    late = {"/power/bus", "/power/pv", "/env/light", "/env/temperature", "/env/wind"}
    arrival = sorted(records, key=lambda r: r[1] + (6_000_000_000 if r[0] in late else 0))
    assert arrival != records
    results = []
    for stream, hold in ((records, 30.0), (arrival, 30.0), (arrival, 0.0)):
        sink = TwinSink(Twin(), lambda r: None, lambda: 0, max_hold_s=hold)
        for topic, t_ns, d in stream:
            sink.handle(Record(topic, t_ns, d))
        assert sink.status()["held"] < len(stream)
        sink.stop()
        results.append((sink.energy(), sink.late))
    (ordered, _), (restored, late_n), (raw, raw_late) = results
    assert late_n == 0 and raw_late > 0
    assert restored == ordered  # the twin saw exactly what a replay shows it
    assert raw != ordered


def test_a_stream_that_stops_does_not_hold_the_twin_back() -> None:
    out: list[Record] = []
    sink = TwinSink(Twin(), out.append, lambda: 0, stale_s=10.0)
    plant = VehiclePlant(load_scenario("paper-track-40kmh"))
    for topic, t_ns, d in plant_records(plant, 120.0, seed=1):
        if topic == "/env/wind" and t_ns - plant.start_utc_ns > 30e9:
            continue  # the anemometer dies after 30 s
        sink.handle(Record(topic, t_ns, d))
    energy = [r for r in out if r.topic == "/twin/energy"]
    assert energy and energy[-1].t_ns - plant.start_utc_ns > 100e9  # not stuck at 30 s


HEAVY_S = 120.0


@pytest.fixture(scope="module")
def heavy_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two minutes of the 850 kg car, logged by a gateway whose twin knew that car: the
    segment metadata carries its [twin.car] (as gateway.runtime.gateway writes it)."""
    from gateway.runtime.twin_sink import TWIN_CAR_METADATA

    car = load_scenario("heavy-wide-track").team_car()
    return _log_drive(tmp_path_factory.mktemp("heavy"), "heavy-wide-track", HEAVY_S,
                      {TWIN_CAR_METADATA: json.dumps(car)})


def test_replay_and_fit_take_the_car_the_log_recorded(
        capsys: pytest.CaptureFixture[str], heavy_drive: Path, tmp_path: Path) -> None:
    from twin_runtime.twin import TwinConfig

    out = tmp_path / "replay.json"
    status, text, err = run(capsys, "replay", str(heavy_drive), "--json", str(out))
    assert status == 0, err
    team = load_scenario("heavy-wide-track").team_car()
    assert f"the log's own [twin.car] ({len(team)} values)" in text
    files = sorted(heavy_drive.rglob("seg-*.mcap"))
    heavy = Twin(TwinConfig(**load_scenario("heavy-wide-track").team_car()))
    expected = replay(heavy, read_records(files, heavy.input_topics))["energy"]
    got = json.loads(out.read_text())["energy"]
    assert got["twin_consumed_kwh"] == pytest.approx(expected["twin_consumed_kwh"], rel=1e-12)
    # a car file given on the command line wins over the log's
    car = tmp_path / "car.toml"
    car.write_text("[twin.car]\nmass_kg = 300\n")
    status, text, err = run(capsys, "replay", str(heavy_drive), "-c", str(car), "--json",
                            str(out))
    assert status == 0, err
    assert f"[twin.car] of {car}" in text
    assert json.loads(out.read_text())["energy"]["twin_consumed_kwh"] != pytest.approx(
        expected["twin_consumed_kwh"], rel=1e-3)
    status, _, err = run(capsys, "fit", str(heavy_drive), "-o", str(tmp_path / "m.json"))
    assert status == 0, err


def test_a_bad_recorded_car_is_exit_2_naming_the_file(capsys: pytest.CaptureFixture[str],
                                                      tmp_path: Path) -> None:
    from gateway.runtime.twin_sink import TWIN_CAR_METADATA

    for meta, says in (("[1, 2]", "not a JSON object"), ('{"mass_kg": -5}', "mass_kg")):
        data = tmp_path / f"d{len(meta)}"
        sink = McapSink(data, "car1", "20261214T020000Z-ef56", clock=Clock(), fsync=False,
                        metadata={TWIN_CAR_METADATA: meta})
        sink.start()
        sink.handle(Record("/power/bus", Clock().now_ns(), {"voltage_v": 96.0,
                                                            "current_a": 1.0,
                                                            "power_w": 96.0}))
        sink.stop()
        status, _, err = run(capsys, "replay", str(data))
        assert status == 2 and "seg-000001.mcap" in err and says in err, err


def test_simulate_takes_the_scenario_car_unless_a_car_file_is_given(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "sim.json"
    args = ("simulate", "--scenario", "heavy-wide-track", "--duration", "120", "--no-plant",
            "--json", str(out))
    status, text, err = run(capsys, *args)
    assert status == 0, err
    assert "scenario's [vehicle] (heavy-wide-track)" in text
    heavy = json.loads(out.read_text())["twin"]["consumed_kwh"]
    status, text, err = run(capsys, *args, "-c", "/dev/null")  # the built-in 600 kg car
    assert status == 0, err
    assert "[twin.car] of /dev/null" in text
    assert json.loads(out.read_text())["twin"]["consumed_kwh"] != pytest.approx(heavy, rel=0.1)


def test_the_gateway_records_its_twin_car_in_every_segment(tmp_path: Path) -> None:
    from gateway.cli.twin import logged_twin_car
    from gateway.runtime import config
    from gateway.runtime.gateway import Gateway

    no_devices = "\n".join(f"[devices.{d}]\nenabled = false" for d in
                           ("wtgahrs1", "nmea", "can", "daq"))
    for twin, expected in (("[twin.car]\nmass_kg = 850\ncd = 0.2\n",
                            {"mass_kg": 850, "cd": 0.2}),
                           ("[twin]\nenabled = false\n", None)):
        car_dir = tmp_path / str(expected is None)
        gw = Gateway(config.parse(f"{no_devices}\n{twin}", "car.toml"), Clock(), car_dir)
        gw.start()
        gw.stop()
        segments = sorted(car_dir.rglob("seg-*.mcap"))
        assert segments and all(logged_twin_car(s) == expected for s in segments)
