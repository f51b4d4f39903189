"""Where a lockstep tick's CPU goes: µs of CPU and thread switches a tick, per process role and
kind of thread, for the bare harness and the full runtime side by side.

    python bench/tick_budget.py --robots 20 --ticks 4000
    python bench/tick_budget.py --robots 3 --ticks 3000 --warmup 0.5 --window 1 --json out.json  # CI smoke

While a run goes, it reads every thread of the world and robot processes (this tool's own child
processes) twice, `--window` seconds apart, once they have all been up `--warmup` seconds: CPU time
from /proc/<pid>/task/<tid>/schedstat (ns), switches from its status file. It divides by the
ticks the window held, estimated as the window's length times the run's own steps/s (a mid-run
tick is a little faster than the run's mean, so the figures are a few per cent high, alike on both
sides). A switch is a thread going to sleep (voluntary) or being preempted; on this kind of
machine each costs more than the message that caused it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bare_harness import measure as measure_bare  # noqa: E402
from bench_distributed import measure_full  # noqa: E402

ROLES = ("world", "robot")


def _children_of(root: int) -> list[int]:
    """Every live descendant of process `root`."""
    children: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                stat = Path(f"/proc/{name}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(name))
    found, frontier = [], [root]
    while frontier:
        kids = children.get(frontier.pop(), [])
        found += kids
        frontier += kids
    return found


def _role(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    tokens = {a.decode(errors="replace") for a in argv}
    return next((r for r in ROLES if r in tokens), None)


def _has_session(pid: int) -> bool:
    """Zenoh's receive threads are up: the process has opened its session."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
        return any(Path(f"/proc/{pid}/task/{t}/comm").read_text().startswith("rx-") for t in tids)
    except OSError:
        return False


def thread_kind(name: str) -> str:
    """Zenoh's runtime names its threads after their pool; the rest run Python."""
    pool = name.split("-", 1)[0]
    return {"rx": "zenoh rx", "app": "zenoh app (tx)", "tx": "zenoh tx", "net": "zenoh net",
            "acc": "zenoh acc"}.get(pool, "python")


def snapshot(pids: dict[int, str]) -> dict[tuple[int, int], tuple[str, str, int, int]]:
    """(pid, tid) -> (role, thread kind, CPU ns, switches) for every thread of `pids`."""
    out = {}
    for pid, role in pids.items():
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            base = f"/proc/{pid}/task/{tid}"
            try:
                ns = int(Path(f"{base}/schedstat").read_text().split()[0])
                status = Path(f"{base}/status").read_text()
            except (OSError, ValueError, IndexError):
                continue
            fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
            switches = int(fields["voluntary_ctxt_switches"]) + int(fields["nonvoluntary_ctxt_switches"])
            out[(pid, int(tid))] = (role, thread_kind(fields["Name"].strip()), ns, switches)
    return out


def budget(before: dict, after: dict, ticks: float, robots: int) -> dict:
    """µs of CPU and switches a tick by role and thread kind; a robot's figures are per robot."""
    rows: dict[str, dict[str, float]] = {}
    total_ns = 0
    for key, (role, kind, ns, switches) in after.items():
        if key not in before:
            continue
        d_ns, d_sw = ns - before[key][2], switches - before[key][3]
        total_ns += d_ns
        per = robots if role == "robot" else 1
        row = rows.setdefault(f"{role}: {kind}", {"cpu_us": 0.0, "switches": 0.0})
        row["cpu_us"] += d_ns / 1000 / ticks / per
        row["switches"] += d_sw / ticks / per
    return {"rows": dict(sorted(rows.items())), "total_cpu_us": total_ns / 1000 / ticks}


def measure(kind: str, robots: int, ticks: int, warmup: float, window: float) -> dict:
    """Run the bare harness or the full runtime (on this thread: the launcher takes signals) and
    sample its processes meanwhile from another."""
    done = threading.Event()
    sampled: dict = {}

    def sample() -> None:
        pids: dict[int, str] = {}
        while not done.is_set():  # until the world and every robot are up
            pids = {p: r for p in _children_of(os.getpid()) if (r := _role(p))}
            if ("world" in pids.values() and sum(r == "robot" for r in pids.values()) >= robots
                    and all(_has_session(p) for p in pids)):
                break
            time.sleep(0.1)
        if done.wait(warmup):
            return
        before, start = snapshot(pids), time.perf_counter()
        if done.wait(window):
            return
        sampled.update(before=before, after=snapshot(pids), elapsed=time.perf_counter() - start)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        figures = measure_bare(robots, ticks) if kind == "bare" else measure_full(robots, ticks)
    finally:
        done.set()
        sampler.join()
    if not sampled:
        raise SystemExit(f"tick_budget: the {kind} run ended before the window closed: give it more --ticks")
    rate = figures["steps_per_second"]
    out = budget(sampled["before"], sampled["after"], rate * sampled["elapsed"], robots)
    return {"kind": kind, "steps_per_second": rate, **out,
            "busy_fraction": out["total_cpu_us"] * rate / 1e6 / (os.cpu_count() or 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--ticks", type=int, default=4000, help="ticks per run (both runs must outlast the window)")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds after every process is up")
    p.add_argument("--window", type=float, default=3.0, help="seconds between the two readings")
    p.add_argument("--json", type=Path, help="also write both budgets to this file")
    args = p.parse_args()
    if args.robots < 1 or args.ticks < 1 or args.window <= 0 or args.warmup < 0:
        p.error("--robots and --ticks must be positive, --window > 0 and --warmup >= 0")
    runs = [measure(kind, args.robots, args.ticks, args.warmup, args.window) for kind in ("bare", "full")]
    bare, full = runs
    print(f"{args.robots} robots: bare {bare['steps_per_second']:.0f} steps/s, full {full['steps_per_second']:.0f}")
    print(f"{'µs of CPU a tick (a robot: per robot)':<38} {'bare':>8} {'full':>8} {'switches bare':>14} {'full':>6}")
    for name in sorted(set(bare["rows"]) | set(full["rows"])):
        b, f = bare["rows"].get(name, {}), full["rows"].get(name, {})
        print(f"{name:<38} {b.get('cpu_us', 0):>8.0f} {f.get('cpu_us', 0):>8.0f} "
              f"{b.get('switches', 0):>14.2f} {f.get('switches', 0):>6.2f}")
    print(f"{'all processes':<38} {bare['total_cpu_us']:>8.0f} {full['total_cpu_us']:>8.0f}")
    print(f"{'cores busy':<38} {bare['busy_fraction']:>8.0%} {full['busy_fraction']:>8.0%}")
    if args.json:
        args.json.write_text(json.dumps({"robots": args.robots, "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
