"""Run a command and report its wall time and peak memory, its child processes included.

    .venv/bin/python scripts/peak_memory.py -- .venv/bin/graphcal calibrate project.toml -o out

Peak RSS counts every resident page, memory-mapped files' too (the shot store's, which the
operating system drops under pressure); peak anonymous RSS counts only the memory the processes
hold themselves: what a drive must fit in. Both are the largest sum over the process tree seen
in samples 0.1 s apart (Linux /proc), so a peak shorter than that can be missed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def _tree(root: int) -> list[int]:
    """``root`` and its descendants."""
    children: dict[int, list[int]] = {}
    for status in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = status.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(status.parent.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def _rss_kb(pid: int) -> tuple[int, int]:
    """(RSS, anonymous RSS) of a process, kB; zeros once it is gone."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return 0, 0
    values = {k: int(v.split()[0]) for k, _, v in (ln.partition(":") for ln in lines)
              if k in ("VmRSS", "RssAnon")}
    return values.get("VmRSS", 0), values.get("RssAnon", 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument("--timeline", type=Path,
                        help="also write every sample (seconds, RSS kB, anonymous RSS kB) here")
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    start = time.perf_counter()
    child = subprocess.Popen(command)
    peak_rss = peak_anon = 0
    samples = []
    while child.poll() is None:
        sums = [_rss_kb(pid) for pid in _tree(child.pid)]
        rss, anon = sum(s[0] for s in sums), sum(s[1] for s in sums)
        peak_rss, peak_anon = max(peak_rss, rss), max(peak_anon, anon)
        samples.append(f"{time.perf_counter() - start:.1f} {rss} {anon}")
        time.sleep(0.1)
    if args.timeline:
        args.timeline.write_text("\n".join(["seconds rss_kb anonymous_rss_kb", *samples]) + "\n")
    figures = {"command": command, "returncode": child.returncode,
               "wall_s": round(time.perf_counter() - start, 2),
               "peak_rss_kb": peak_rss, "peak_anonymous_rss_kb": peak_anon}
    print(f"wall {figures['wall_s']:.1f} s, peak RSS {peak_rss / 1e6:.2f} GB, peak anonymous "
          f"RSS {peak_anon / 1e6:.2f} GB (return code {child.returncode})", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    sys.exit(child.returncode)


if __name__ == "__main__":
    main()
