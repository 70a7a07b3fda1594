"""Run one fuzz harness under atheris (coverage-guided, libFuzzer).

    python tests/fuzz/run_atheris.py NAME [libFuzzer args...]
    python tests/fuzz/run_atheris.py NAME --merge      # minimize tests/fuzz/corpus/NAME
    python tests/fuzz/run_atheris.py --list

The corpus lives in ``tests/fuzz/corpus/NAME/`` (seeded from ``tests/fuzz/seeds.py`` when
empty), crashes go to ``tests/fuzz/crashes/NAME/``. Example campaign step:

    python tests/fuzz/run_atheris.py wit -runs=1000000 -max_total_time=300

atheris is an optional dependency (``pip install atheris``); ``make test`` does not need
it: tests/fuzz/test_fuzz_regressions.py replays the corpora with plain Python.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


INSTRUMENTED = ("drivers", "gateway", "cloud", "pynmea2", "tomllib", "yarl", "mcap")


def _seed_corpus(name: str, corpus: Path) -> None:
    from tests.fuzz.seeds import SEEDS

    corpus.mkdir(parents=True, exist_ok=True)
    if any(corpus.iterdir()):
        return
    for data in SEEDS[name]():
        (corpus / f"seed-{hashlib.sha1(data).hexdigest()[:16]}").write_bytes(data)


def _merge(name: str, extra: list[str]) -> int:
    """libFuzzer -merge=1 of the corpus into a fresh directory, which then replaces it."""
    corpus = HERE / "corpus" / name
    _seed_corpus(name, corpus)
    with tempfile.TemporaryDirectory(prefix=f"merge-{name}-") as tmp:
        new = Path(tmp) / "new"
        new.mkdir()
        # -use_counters=0: keep the inputs that reach new edges (not new hit counts), which
        # keeps a corpus at tens of files
        counters = [] if any(a.startswith("-use_counters") for a in extra) else [
            "-use_counters=0"]
        rc = subprocess.call([sys.executable, __file__, name, "-merge=1", *counters, str(new),
                              str(corpus), *extra])
        if rc != 0 or not any(new.iterdir()):
            print(f"merge of {name} failed (rc {rc}); corpus left as it was", file=sys.stderr)
            return rc or 1
        shutil.rmtree(corpus)
        shutil.copytree(new, corpus)
    files = list(corpus.iterdir())
    print(f"{name}: corpus {len(files)} files, {sum(f.stat().st_size for f in files)} bytes")
    return 0


def main(argv: list[str]) -> int:
    from tests.fuzz.harnesses import HARNESSES

    if len(argv) < 2 or argv[1] in ("-h", "--help", "--list"):
        print(__doc__)
        print("harnesses:", " ".join(HARNESSES))
        return 0 if len(argv) >= 2 else 2
    name, extra = argv[1], argv[2:]
    instrument_all = "--instrument-all" in extra
    extra = [a for a in extra if a != "--instrument-all"]
    if name not in HARNESSES:
        print(f"unknown harness {name!r}; one of: {' '.join(HARNESSES)}", file=sys.stderr)
        return 2
    if "--merge" in extra:
        return _merge(name, [a for a in extra if a != "--merge"])

    import atheris

    from tests.fuzz import harnesses
    from tests.fuzz.seeds import SEEDS

    logging.disable(logging.CRITICAL)  # decoders log what they skip: noise at 1000s/s
    harnesses.TOLERATE_KNOWN = "--strict" not in extra
    extra = [a for a in extra if a != "--strict"]
    harness = HARNESSES[name]
    # Import every module the harness reaches (running the seeds loads them) with the
    # project's own packages instrumented for coverage feedback; ``--instrument-all``
    # instruments every loaded module too (stdlib, pynmea2, mcap...: more edges, slower).
    with atheris.instrument_imports(include=list(INSTRUMENTED)):
        for data in SEEDS[name]():
            harness(data)
    if instrument_all:
        atheris.instrument_all()
    crashes = HERE / "crashes" / name
    crashes.mkdir(parents=True, exist_ok=True)
    # libFuzzer re-runs argv[0] for -merge=1 (and -fork): make it a script that runs this
    # file with this interpreter and this harness.
    wrappers = Path(tempfile.gettempdir()) / f"sungate-fuzz-wrappers-{os.getuid()}"
    wrappers.mkdir(exist_ok=True)
    wrapper = wrappers / f"fuzz-{name}"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{Path(__file__).resolve()}" '
                       f'{name} "$@"\n')
    wrapper.chmod(0o755)
    args = [str(wrapper), *extra]
    if not any(a.startswith("-artifact_prefix=") for a in extra):
        args.append(f"-artifact_prefix={crashes}{os.sep}")
    if not any(a.startswith("-merge") for a in extra):
        corpus = HERE / "corpus" / name
        _seed_corpus(name, corpus)
        if not any(not a.startswith("-") for a in extra):
            args.append(str(corpus))
    atheris.Setup(args, harness)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
