"""Whole `deflect` commands as a user runs them: wall time and peak memory of a process.

* `deflect run` on a 5-minute recording of the sample arm (simulated once: encoders at 50 Hz,
  two IMUs at 100 Hz, the end-effector marker) and on the 40 s sample log, warm (the kernels in
  numba's on-disk cache, the files in the page cache), plots off and on;
* `deflect compare` on the 5-minute recording (naive FK, direct fusion, the filter and the
  config's two variants: three filters, two at a time on a machine with two cores);
* `deflect --help` (what every command pays before it starts).

Each figure is the median (and range) of ``--repeat`` fresh processes; the peak resident
memory is the child's ``ru_maxrss``. Targets (issue 13): a 5-minute run in 4 s or less with at
most 300 MB, the sample log in 1.5 s or less, `--help` in 0.3 s or less.

    .venv/bin/python benchmarks/bench_run.py [--repeat 5] [--dir DIR]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFLECT = str(Path(sys.executable).parent / "deflect")
CONFIG = ROOT / "configs" / "arm4_imu_ee.toml"
SAMPLE = ROOT / "sample_logs" / "arm4.mcap"


_PROBE = (
    "import resource, subprocess, sys, time\n"
    "t0 = time.perf_counter()\n"
    "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
    "anon = 0\n"
    "while p.poll() is None:\n"
    "    try:\n"
    "        with open(f'/proc/{p.pid}/status') as f:\n"
    "            for line in f:\n"
    "                if line.startswith('RssAnon:'):\n"
    "                    anon = max(anon, int(line.split()[1]))\n"
    "    except OSError:\n"
    "        pass\n"
    "    time.sleep(0.01)\n"
    "assert p.returncode == 0, p.returncode\n"
    "print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
    "anon)\n"
)


# As a user's machine runs them: bytecode cached (an environment that forbids writing it makes
# every command compile deflect's ~60 modules again, ~0.2 s).
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def timed(args: list[str]) -> tuple[float, float, float]:
    """Wall time (s), peak RSS (MB) and peak anonymous memory (MB) of one process: run from a
    fresh probe process, whose only child it is (ru_maxrss of the children is the largest
    child's so far). The RSS also counts the shared libraries' pages mapped from the page
    cache (file-backed, shared, reclaimable: libllvmlite.so alone maps 20–75 MB of its 180 MB,
    depending on how the kernel cached the file); the anonymous memory (RssAnon, sampled every
    10 ms) is the process's own."""
    res = subprocess.run([sys.executable, "-c", _PROBE, *args], check=True,
                         capture_output=True, text=True, env=ENV)
    wall, kb, anon = res.stdout.split()
    return float(wall), float(kb) / 1024.0, float(anon) / 1024.0


def figure(label: str, args: list[str], repeat: int, target_s: float | None = None,
           target_mb: float | None = None) -> None:
    subprocess.run(args, check=True, capture_output=True, env=ENV)  # warm: caches, kernels
    runs = [timed(args) for _ in range(repeat)]
    walls = [w for w, _, _ in runs]
    rss = max(m for _, m, _ in runs)
    anon = max(a for _, _, a in runs)
    goal = []
    if target_s is not None:
        goal.append(f"target <= {target_s:g} s")
    if target_mb is not None:
        goal.append(f"<= {target_mb:g} MB")
    print(f"  {label:44s} {statistics.median(walls):6.2f} s median "
          f"({min(walls):.2f}-{max(walls):.2f}), peak RSS <= {rss:5.0f} MB "
          f"(anonymous {anon:4.0f} MB)"
          f"{'   (' + ', '.join(goal) + ')' if goal else ''}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dir", type=Path, help="keep the 5-minute recording here (made once)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        long_log = folder / "arm4_5min.mcap"
        if not long_log.exists():
            subprocess.run([DEFLECT, "simulate", str(CONFIG), "-o", str(long_log), "--duration",
                            "300", "--seed", "1", "-q"], check=True)
        out = folder / "out"
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
              f"{args.repeat} runs per figure")
        run = [DEFLECT, "run", str(CONFIG)]
        figure("deflect run, 5-minute recording, no plots",
               [*run, str(long_log), "-o", str(out), "--force", "-q", "--set",
                "report.plots=false"], args.repeat, 4.0, 300.0)
        figure("deflect run, 5-minute recording, plots",
               [*run, str(long_log), "-o", str(out), "--force", "-q"], args.repeat)
        figure("deflect run, 40 s sample log, no plots",
               [*run, str(SAMPLE), "-o", str(out), "--force", "-q", "--set",
                "report.plots=false"], args.repeat, 1.5)
        figure("deflect run, 40 s sample log, plots",
               [*run, str(SAMPLE), "-o", str(out), "--force", "-q"], args.repeat)
        figure("deflect compare, 5-minute recording, no plots",
               [DEFLECT, "compare", str(CONFIG), str(long_log), "-o", str(folder / "cmp"),
                "--force", "-q", "--set", "report.plots=false"], args.repeat)
        figure("deflect --help", [DEFLECT, "--help"], args.repeat, 0.3)


if __name__ == "__main__":
    main()
