"""Run one sungate subcommand's parser in-process, the way `sungate ...` would."""

from __future__ import annotations

import argparse
from collections.abc import Callable

import pytest


def run_subcommand(configure: Callable[[argparse.ArgumentParser], None], prog: str,
                   capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Parse ``argv`` like ``prog ...``, call the chosen func(args); (status, out, err)."""
    parser = argparse.ArgumentParser(prog=prog)
    configure(parser)
    args = parser.parse_args(argv)
    status = args.func(args)
    out, err = capsys.readouterr()
    return status, out, err
