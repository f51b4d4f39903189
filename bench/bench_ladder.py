"""Where the full runtime's time goes: a ladder from the bare harness to the full runtime.

Each rung adds one part of the runtime to the one before, in the same processes and topology (a
20-robot peer mesh by default): the robots decode their frame, step their brain, encode their own
act, save their state every 50 ticks; then the world becomes the runtime's `swarm world`; the last
rung is the full runtime (`swarm run`: the robot node's own bookkeeping, its queries to the peers it
met, its status reports). The rungs run in turn, --repeat times, so a slow spell of the machine
hits every rung; each rung's figure is its median run, and what a part costs is the difference in
milliseconds per tick from the rung below.

    python bench/bench_ladder.py --robots 20 --ticks 1000 --repeat 3

The runtime's world counts its ticks from the start of the run; the bare one after 100 ticks of
warm-up (so its first rungs look a little quicker than a like-for-like count would make them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bare_harness import measure as measure_bare  # noqa: E402
from bare_harness import median_run  # noqa: E402
from bench_distributed import measure_full  # noqa: E402

RUNGS = [  # (name, the bare harness's --work, --real-world); None: the full runtime
    ("bare harness", "none", False),
    ("+ decode the frame", "decode", False),
    ("+ step the brain", "brain", False),
    ("+ encode the act", "act", False),
    ("+ save every 50 ticks", "save", False),
    ("+ the runtime's world", "save", True),
    ("full runtime", None, False),
]


def measure_rung(rung: tuple[str, str | None, bool], robots: int, ticks: int) -> float:
    _, work, real_world = rung
    if work is None:
        return measure_full(robots, ticks)["steps_per_second"]
    return measure_bare(robots, ticks, work=work, real_world=real_world)["steps_per_second"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--ticks", type=int, default=1000)
    p.add_argument("--repeat", type=int, default=3, help="runs of every rung, in turn; medians are reported")
    p.add_argument("--json", type=Path, help="also write the rungs to this file")
    args = p.parse_args()
    if args.robots < 1 or args.ticks < 1 or args.repeat < 1:
        p.error("--robots, --ticks and --repeat must be at least 1")
    runs: list[list[float]] = [[] for _ in RUNGS]
    for _ in range(args.repeat):
        for i, rung in enumerate(RUNGS):
            runs[i].append(measure_rung(rung, args.robots, args.ticks))
    print(f"{'rung':<24} {'steps/s':>8} {'runs':>17} {'ms/tick':>8} {'+ms/tick':>9} {'of bare':>8}")
    rows, below = [], None
    bare = median_run(runs[0])
    for (name, work, real_world), steps in zip(RUNGS, runs, strict=True):
        median = median_run(steps)
        ms = 1000.0 / median
        added = ms - below if below is not None else None
        rows.append({"rung": name, "work": work, "real_world": real_world, "steps_per_second": median,
                     "runs": steps, "ms_per_tick": ms, "added_ms_per_tick": added, "of_bare": median / bare})
        spread = f"{min(steps):.0f}-{max(steps):.0f}"
        print(f"{name:<24} {median:>8.1f} {spread:>17} {ms:>8.2f} "
              f"{'' if added is None else f'{added:+.2f}':>9} {median / bare:>8.2f}", flush=True)
        below = ms
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
