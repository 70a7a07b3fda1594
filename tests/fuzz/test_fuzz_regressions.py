"""Replay the fuzzing corpora, crashes and seeds through their harnesses, in plain Python.

No atheris needed: every file in ``tests/fuzz/corpus/NAME/`` and ``tests/fuzz/crashes/NAME/``
goes through ``tests.fuzz.harnesses.fuzz_NAME``, as do the seeds of ``tests/fuzz/seeds.py``.
A crash input of a bug that is still open is listed in :data:`OPEN_BUGS` and expected to
fail with its exception (strict: once the bug is fixed the test says so, and the entry
must go). docs/RELIABILITY.md, "Coverage-guided fuzzing", tells the story of each.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fuzz import harnesses
from tests.fuzz.seeds import SEEDS

HERE = Path(__file__).resolve().parent

#: crash file (NAME/file) -> (exception it raises while the bug is open, the bug)
OPEN_BUGS: dict[str, tuple[type[BaseException], str]] = {
    "mcap/crash-9d5824f467e700a20bb24027b51f02920cb94325": (
        AssertionError, "repair keeps a chunk (CRC fine) that iter_messages then calls a "
        "torn CHUNK record at byte 371: repair and reader disagree on the same bytes"),
    "mcap/crash-9ec23dc5e1f3f94343818fd1932065b7aaca4e74": (
        AssertionError, "gateway/mcaplog/reader.py iter_messages: the chunk holding the "
        "channel records is corrupt; file order yields 0 messages (orphans), log-time "
        "order yields 10 (it finds the channels in the summary)"),
}


def _files(kind: str) -> list[Path]:
    return sorted(p for p in (HERE / kind).glob("*/*") if p.is_file()
                  and not p.name.startswith("."))


def test_every_harness_has_seeds() -> None:
    assert set(SEEDS) == set(harnesses.HARNESSES)
    for kind in ("corpus", "crashes"):
        for p in _files(kind):
            assert p.parent.name in harnesses.HARNESSES, f"{p}: no harness of that name"


@pytest.mark.parametrize("name", sorted(harnesses.HARNESSES))
def test_seeds_and_corpus(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The seeds pass the harness's contract, strictly; the minimized corpus passes it
    with the open bugs tolerated, as in the campaign that kept it (a corpus input may
    reach a known bug: the strict check of each is its crash input, below)."""
    fn = harnesses.HARNESSES[name]
    for data in SEEDS[name]():
        fn(data)
    monkeypatch.setattr(harnesses, "TOLERATE_KNOWN", True)
    for path in sorted((HERE / "corpus" / name).glob("*")):
        fn(path.read_bytes())


def _crash_params() -> list[object]:
    params: list[object] = []
    for p in _files("crashes"):
        key = f"{p.parent.name}/{p.name}"
        bug = OPEN_BUGS.get(key)
        marks = [pytest.mark.xfail(raises=bug[0], strict=True, reason=bug[1])] if bug else []
        params.append(pytest.param(p, id=key, marks=marks))
    return params


@pytest.mark.parametrize("path", _crash_params())
def test_crash_inputs(path: Path) -> None:
    """Every input that once crashed a harness passes it now (or is a known open bug)."""
    assert not harnesses.TOLERATE_KNOWN
    harnesses.HARNESSES[path.parent.name](path.read_bytes())


def test_open_bugs_have_their_inputs() -> None:
    for key in OPEN_BUGS:
        assert (HERE / "crashes" / key).is_file(), key
