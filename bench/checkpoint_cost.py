"""What a world checkpoint costs as a run grows: ms of wall time and of CPU, and bytes written, at
given run lengths, with the trace and metrics rows journaled (as the world does, swarm/journal.py)
beside written whole into the checkpoint (as before the journal).

    python bench/checkpoint_cost.py                    # at 10^4, 10^5 and 10^6 ticks, 20 robots
    python bench/checkpoint_cost.py --ticks 1000,20000 --checkpoints 3 --dir /tmp --json out.json  # CI smoke

Each checkpoint follows 100 more ticks and one more metrics row, as in a run with the defaults
(`--checkpoint-every 100`, `--log-every 100`). The trace and rows before are made up, not stepped:
only their size matters here.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bare_harness import clean_spec  # noqa: E402

from swarm.genome import GenomeLayout, Genomes  # noqa: E402
from swarm.persist import save_npz_atomic  # noqa: E402
from swarm.recorder import Recorder, RobotsView  # noqa: E402
from swarm.world_files import CHECKPOINT  # noqa: E402
from worldsim.world import World  # noqa: E402

EVERY = 100  # ticks between checkpoints, and between metrics rows


def cost(ticks: int, checkpoints: int, folder: Path, journaled: bool) -> dict[str, float]:
    """Mean ms of wall time and of CPU a checkpoint, and bytes written a checkpoint, after `ticks`."""
    spec = clean_spec(20, ticks + EVERY * (checkpoints + 1))
    world, genomes = World(spec.scenario, 1), Genomes(GenomeLayout())
    recorder = Recorder(folder if journaled else None, world, spec.steps, EVERY, {}, genomes)
    robots = RobotsView(genome=np.zeros((20, genomes.layout.size)), utility=np.ones(20), energy=np.ones(20),
                        tool=np.ones(20, dtype=np.int64), deaths=0, embryo_updates=0)
    recorder.trace[:ticks] = np.random.default_rng(1).uniform(1e4, 2e4, ticks)
    row = recorder.record_interval(0, robots)
    recorder.rows = [{**row, "tick": t} for t in range(EVERY, ticks + 1, EVERY)]
    world.tick = ticks
    recorder.checkpoint_state()  # the journal takes up the made-up past at once (a real run appended it as it went)
    journal = folder / "world_journal.bin"
    wall = cpu = written = 0.0
    for _ in range(checkpoints):
        world.tick += EVERY
        recorder.rows.append({**row, "tick": world.tick})
        before = journal.stat().st_size if journal.exists() else 0
        w, c = time.perf_counter(), time.process_time()
        save_npz_atomic(folder / CHECKPOINT, {**world.state(), **recorder.checkpoint_state()})
        wall, cpu = wall + time.perf_counter() - w, cpu + time.process_time() - c
        after = journal.stat().st_size if journal.exists() else 0
        written += (folder / CHECKPOINT).stat().st_size + after - before
    return {"wall_ms": wall / checkpoints * 1e3, "cpu_ms": cpu / checkpoints * 1e3, "bytes": written / checkpoints}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", default="10000,100000,1000000", help="run lengths, comma-separated")
    ap.add_argument("--checkpoints", type=int, default=20, help="checkpoints timed at each length")
    ap.add_argument("--dir", type=Path, default=Path("runs"), help="where the files go (a temporary folder in it)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        lengths = [int(t) for t in args.ticks.split(",")]
    except ValueError:
        lengths = []
    if not lengths or min(lengths) < EVERY or args.checkpoints < 1:
        print(f"checkpoint_cost: --ticks must be comma-separated numbers of at least {EVERY}, --checkpoints at "
              "least 1", file=sys.stderr)
        return 2
    args.dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for ticks in lengths:
        for journaled in (True, False):
            with tempfile.TemporaryDirectory(dir=args.dir) as folder:
                rows.append({"ticks": ticks, "way": "journaled" if journaled else "whole",
                             **cost(ticks, args.checkpoints, Path(folder), journaled)})
    print(f"{'ticks':>9} {'way':<10} {'wall ms':>8} {'CPU ms':>8} {'KB written':>11}")
    for r in rows:
        print(f"{r['ticks']:>9} {r['way']:<10} {r['wall_ms']:8.2f} {r['cpu_ms']:8.2f} {r['bytes'] / 1e3:11.1f}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
