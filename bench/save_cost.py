"""What one robot state save costs, in µs of CPU and of wall time: the robot's own save
(`StateSlots`: in place into two files in turn, `fdatasync`) beside a new `.npz` written atomically
(a temporary file, `fsync`, a rename, an `fsync` of the folder), on a robot's real brain state.

    python bench/save_cost.py                 # 300 saves each, in the runs/ folder's file system
    python bench/save_cost.py --saves 20 --dir /tmp --json out.json   # CI smoke

Measured warm, in a loop: inside a running swarm a save costs about twice as much, with every cache
cold (README, "The tick's CPU budget").
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bare_harness import clean_spec  # noqa: E402

from swarm.brain import Body, Brains  # noqa: E402
from swarm.persist import StateSlots, save_npz_atomic  # noqa: E402


def per_save(save: Callable[[], None], saves: int) -> tuple[float, float]:
    """(µs of CPU, µs of wall time) a save, the mean of `saves`."""
    save()  # the files exist and the code is warm
    cpu, wall = time.process_time(), time.perf_counter()
    for _ in range(saves):
        save()
    return (time.process_time() - cpu) / saves * 1e6, (time.perf_counter() - wall) / saves * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--saves", type=int, default=300)
    ap.add_argument("--dir", type=Path, default=Path("runs"), help="where the files go (a temporary folder in it)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.saves < 1:
        print("save_cost: --saves must be at least 1", file=sys.stderr)
        return 2
    args.dir.mkdir(parents=True, exist_ok=True)
    spec = clean_spec(1, 1)  # the benchmarks' brain and body
    brains = Brains([0], spec.params, Body.of(spec.scenario), seed=1)
    rows = []
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        slots = StateSlots(Path(folder), "brain")
        ways = {"StateSlots (the robot's)": lambda: slots.save(brains.state()),
                "npz, rename, fsyncs": lambda: save_npz_atomic(Path(folder) / "brain.npz", brains.state())}
        for name, save in ways.items():
            cpu, wall = per_save(save, args.saves)
            rows.append({"way": name, "saves": args.saves, "cpu_us": cpu, "wall_us": wall})
        slots.close()
    print(f"{'way':<26} {'CPU µs':>8} {'wall µs':>8}")
    for row in rows:
        print(f"{row['way']:<26} {row['cpu_us']:8.0f} {row['wall_us']:8.0f}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
