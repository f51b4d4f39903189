"""Lockstep steps per second of the distributed runtime for 20, 50 and 100 robot processes, beside
the bare harness (same message pattern and topology, no algorithm) measured in the same run, and
the resident memory of the robot processes.

    python bench/bench_distributed.py                  # 20,50,100 robots, 2000 ticks
    python bench/bench_distributed.py --robots 20 --ticks 300   # the CI smoke run
    python bench/bench_distributed.py --robots 20 --ticks 1000 --repeat 5   # alternated pairs, medians

On a loaded 2-core machine one run's steps/s can swing by half from the next's, so --repeat K
alternates K bare and full runs and reports the median runs, with the range of the K pairs' ratios.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bare_harness import DEADLINE, clean_spec, median_run  # noqa: E402
from bare_harness import measure as measure_bare  # noqa: E402

from swarm import __version__  # noqa: E402
from swarm.launcher import LaunchError, Network, run_swarm  # noqa: E402


def measure_full(robots: int, ticks: int, seed: int = 1, router: bool = False) -> dict:
    spec = clean_spec(robots, ticks, seed)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            s = run_swarm(spec, Path(tmp) / "run", net=Network(router=router))
        except LaunchError:  # keep the logs of a failed run: the folder is about to go
            kept = Path(tempfile.gettempdir()) / f"bench-failed-{robots}-{'router' if router else 'mesh'}"
            shutil.rmtree(kept, ignore_errors=True)
            shutil.copytree(Path(tmp) / "run" / "logs", kept)
            print(f"run failed; logs kept in {kept}", file=sys.stderr)
            raise
    return {"steps_per_second": s["steps_per_second"], "robot_rss_mb_max": s["robot_rss_mb_max"],
            "robot_rss_mb_mean": s["robot_rss_mb_mean"], "world_rss_mb": s["world_rss_mb"],
            "tick_wait_p50_ms": s["tick_wait_p50_ms"], "tick_wait_p99_ms": s["tick_wait_p99_ms"],
            "acts_missing": s["world_counters"]["acts_missing"], "queries_failed": s["genome_queries_failed"],
            "queries_made": sum(s["genome_queries_made"].values()),
            "peers_unanswered": s.get("genome_peers_unanswered") or {}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", default="20,50,100")
    p.add_argument("--ticks", type=int, default=2000)
    p.add_argument("--repeat", type=int, default=1, help="alternated bare/full runs per row; medians are reported")
    p.add_argument("--seed", type=int, default=1, help="the full runtime's seed (default: 1)")
    p.add_argument("--json", type=Path, help="also write the rows (with ticks, repeat, seed, version) to this file")
    p.add_argument("--topologies", default="mesh", help="mesh (peer to peer), router (all clients of one "
                   "router), or both: mesh,router")
    args = p.parse_args()
    rows = []
    print(f"{'robots':>6} {'topology':>8} {'bare st/s':>10} {'full st/s':>10} {'ratio':>6} {'pairs':>11} "
          f"{'p50 ms':>7} {'p99 ms':>7} {'robot RSS MB (max/mean)':>24} {'world RSS':>9} {'queries failed':>15}")
    topologies = args.topologies.split(",")
    for n in [int(x) for x in args.robots.split(",")]:
        bares: dict[str, list[float]] = {t: [] for t in topologies}
        fulls: dict[str, list[dict]] = {t: [] for t in topologies}
        given_up = dict.fromkeys(topologies, 0)  # bare ticks whose acts did not all come within the deadline
        for _ in range(args.repeat):  # alternated, so a slow spell of the machine hits both sides
            for topology in topologies:  # each topology beside a bare harness of the same topology
                router = topology == "router"
                bare_run = measure_bare(n, args.ticks, router=router)
                bares[topology].append(bare_run["steps_per_second"])
                given_up[topology] += bare_run.get("ticks_given_up", 0)
                fulls[topology].append(measure_full(n, args.ticks, seed=args.seed, router=router))
        for topology in topologies:
            runs, bare_runs = fulls[topology], bares[topology]
            bare = median_run(bare_runs)
            pairs = [f["steps_per_second"] / b for f, b in zip(runs, bare_runs, strict=True)]
            full = median_run(runs, key=lambda f: f["steps_per_second"])
            row = {"robots": n, "topology": topology, "ticks": args.ticks, "repeat": args.repeat, "seed": args.seed,
                   "version": __version__, "bare_steps_per_second": bare, **full,
                   "ratio": full["steps_per_second"] / bare, "pair_ratios": pairs, "bare_runs": bare_runs,
                   "full_runs": [f["steps_per_second"] for f in runs], "bare_ticks_given_up": given_up[topology]}
            rows.append(row)
            spread = f"{min(pairs):.2f}-{max(pairs):.2f}"
            print(f"{n:>6} {topology:>8} {bare:>10.1f} {row['steps_per_second']:>10.1f} "
                  f"{row['ratio']:>6.2f} {spread:>11} {row['tick_wait_p50_ms']:>7.2f} {row['tick_wait_p99_ms']:>7.2f} "
                  f"{row['robot_rss_mb_max']:>12.1f} / {row['robot_rss_mb_mean']:<9.1f} {row['world_rss_mb']:>9.1f} "
                  f"{row['queries_failed']:>6} / {row['queries_made']:<6}", flush=True)
            unanswered = [f["peers_unanswered"] for f in runs if f["peers_unanswered"]]
            if unanswered:  # which pairs: the run's folder, with its logs, is gone by now
                print(f"  (genome queries unanswered, by asker and peer, in each run that had any: {unanswered})",
                      flush=True)
            if given_up[topology]:
                print(f"  (the bare harness gave up on {given_up[topology]} ticks after {DEADLINE:.0f} s: a frame "
                      "or act was lost)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
