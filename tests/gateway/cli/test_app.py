"""The sungate command line: -v/-q anywhere, the log level they give, one exit convention."""

from __future__ import annotations

import logging

import pytest

from gateway.cli.app import build_parser, log_level, main
from gateway.cli.exits import EXIT_FAILURE, EXIT_USAGE, UsageError, exit_status
from gateway.core.errors import ConfigError, DeviceError, LogError


@pytest.mark.parametrize("argv, verbose, quiet", [
    (["run", "--mock"], 0, 0),
    (["-v", "run"], 1, 0),
    (["run", "-vv"], 2, 0),
    (["run", "-q"], 0, 1),
    (["-q", "demo"], 0, 1),
    (["log", "info", "-v", "x.mcap"], 1, 0),
    (["log", "-q", "info", "x.mcap"], 0, 1),
    (["twin", "replay", "x.mcap", "-qq"], 0, 2),
    (["cloud", "serve", "--data", "d", "-v"], 1, 0),
])
def test_verbosity_flags_work_before_and_after_the_subcommand(argv, verbose, quiet):
    args = build_parser().parse_args(argv)
    assert (args.verbose, args.quiet) == (verbose, quiet)


def test_the_log_level_of_long_running_and_short_commands():
    assert log_level("run", 0, 0) == logging.INFO
    assert log_level("run", 1, 0) == logging.DEBUG
    assert log_level("run", 0, 1) == logging.WARNING
    assert log_level("log", 0, 0) == logging.WARNING
    assert log_level("log", 5, 0) == logging.DEBUG
    assert log_level("demo", 0, 9) == logging.CRITICAL


def test_bad_input_is_exit_2_and_a_runtime_failure_exit_1():
    for exc in (UsageError("x"), ConfigError("x"), LogError("x")):
        assert exit_status(exc) == EXIT_USAGE
    assert exit_status(DeviceError("x")) == EXIT_FAILURE


def test_an_error_is_one_line_naming_the_command(tmp_path, capsys):
    bad = tmp_path / "car.toml"
    bad.write_text("[vehicle]\nid = 3\n")
    assert main(["run", "-c", str(bad), "--duration", "1"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sungate run: {bad}: vehicle.id must be str, got 3"]
