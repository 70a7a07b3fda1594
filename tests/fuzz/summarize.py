"""Figures of a campaign from its logs: ``python tests/fuzz/summarize.py [LOGDIR]``.

One Markdown table row per harness: executions, seconds, final libFuzzer ``cov``/``ft``,
the minimized corpus (files, bytes) and the crash inputs stored for it.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    logs = Path(argv[1] if len(argv) > 1 else "/tmp/sungate-fuzz-logs")
    print("| target | executions | time (s) | exec/s | cov | ft | corpus files | corpus bytes "
          "| crashes stored |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    total = 0
    for log in sorted(logs.glob("*.log")):
        if log.name.endswith(".merge.log"):
            continue
        name = log.stem
        text = log.read_text(errors="replace")
        runs = sum(int(x) for x in re.findall(r"stat::number_of_executed_units: (\d+)", text))
        secs = sum(int(x) for x in re.findall(r"Done \d+ runs in (\d+) second", text))
        cov = re.findall(r"cov: (\d+) ft: (\d+)", text)
        corpus = [p for p in (HERE / "corpus" / name).glob("*") if p.is_file()]
        crashes = [p for p in (HERE / "crashes" / name).glob("*") if p.is_file()]
        total += runs
        c, f = cov[-1] if cov else ("?", "?")
        rate = runs // secs if secs else 0
        print(f"| {name} | {runs:,} | {secs} | {rate:,} | {c} | {f} | {len(corpus)} | "
              f"{sum(p.stat().st_size for p in corpus):,} | {len(crashes)} |")
    print(f"\ntotal executions: {total:,}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
