"""How a supervised `swarm run` part ends: the world done, the world stuck after its results, or
every robot gone for good with the world still waiting; how far it got (`ticks_done`); and the
status of a robots part, from its robots' exit codes (`robots_part_status`)."""

from __future__ import annotations

import json
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarm.persist import read_json
from swarm.runconfig import RunSpec
from swarm.supervisor import Child, Supervisor
from swarm.world_files import DONE

WORLD_EXIT_GRACE = 15.0  # s a world that wrote its results may take to leave (its Zenoh close is well under 1 s)
# s every robot may be gone for good before the world, holding its clock with none to step, is stopped: robots
# leave on the world's `end`, which comes after its results, so a finished run never waits on this. Long enough
# for a world stopped from outside after its robots (swarm chaos does that, a service stop may) to checkpoint and
# write its results, which stop this: at 2 s, a loaded world was taken for one holding its clock
ROBOTS_GONE_GRACE = 10.0


WORLD_DONE = "done"  # the world exited (or, for a robots-only part, every robot did)
WORLD_HUNG = "world hung"  # the world wrote its results but did not exit within WORLD_EXIT_GRACE, and was stopped
ROBOTS_GONE = "robots gone"  # every robot left for good; the world, still running, has none to step


def supervise_until_done(sup: Supervisor, world: Child | None, robots: list[Child], out: Path, spec: RunSpec,
                          progress: Callable[[int, int], None] | None, began: float) -> str:
    """Poll until the world is done (or, for a robots-only part, every robot is); says how it ended.
    WORLD_HUNG: a world's Zenoh session's close can hang under a heavy load (a hundred processes that
    cannot all link), and the run is over. ROBOTS_GONE: the world would hold its clock for a robot to
    come back, forever; the caller stops it. `began`: the wall-clock time before the world was spawned,
    so results it wrote before this call (a launcher slow to get here) are this run's, an older run's not."""
    last_sample = 0.0
    finished: float | None = None  # when the world's DONE file appeared while it was still running
    gone: float | None = None  # since when every robot has been gone for good, the world still stepping
    while not (world.done if world is not None else all(c.done for c in robots)):
        time.sleep(0.1)
        sup.supervise()
        now = time.monotonic()
        if world is not None and robots and all(c.done for c in robots) and not _world_leaving(out, began):
            gone = gone or now
            if now - gone > ROBOTS_GONE_GRACE:
                return ROBOTS_GONE
        else:
            gone = None
        if world is not None and world.proc.poll() is None and (out / DONE).exists():
            finished = finished or now
            if now - finished > WORLD_EXIT_GRACE:
                end_progress(progress)
                print(f"swarm: the world wrote its results but had not exited {WORLD_EXIT_GRACE:.0f} s later "
                      f"(see {world.log}); stopping it", file=sys.stderr, flush=True)
                sup.stop_all()
                return WORLD_HUNG
        if now - last_sample > 1.0:
            sup.sample_memory()
            last_sample = now
            if progress is not None and world is not None:
                progress(ticks_done(out), spec.steps)
    return WORLD_DONE


def _world_leaving(out: Path, since: float) -> bool:
    """The world has written its results since `since` (at its end, or when stopped early: a SIGTERM from
    outside), and is on its way out: its robots left on the `end` it put after them."""
    try:
        return (out / DONE).exists() or (out / "summary.json").stat().st_mtime >= since
    except OSError:
        return False


def robots_gone(robots: list[Child]) -> tuple[str, bool]:
    """Every robot left for good before the world's end: the one line that says how, and whether the run
    failed (some robot did) or was interrupted (all exited 0: stopped from outside, or each saved state
    says the run is over)."""
    failed = {c.name: c.proc.returncode for c in robots if c.proc.returncode != 0}
    if failed:
        shown = ", ".join(f"{name} (status {code})" for name, code in list(failed.items())[:5])
        more = f" and {len(failed) - 5} more" if len(failed) > 5 else ""
        return (f"every robot of this run is gone for good, {len(failed)} of them failed: {shown}{more} "
                f"(see {robots[0].log.parent}/); the world had none left to step"), True
    return ("every robot of this run left, each with status 0: stopped from outside this run, or its saved state "
            "says the run is over; the world had none left to step, so it is stopped. `swarm run --resume` with "
            "the same flags carries the run on"), False


def wait_for_robot_reports(out: Path, ids: list[str], timeout: float) -> None:
    """Up to `timeout` for the robot.json of each robot whose folder is in `out`: a robot of this host (or of
    one sharing the folder) writes it on its way out (one killed and not restarted writes none, and the merge
    takes its last save's report). One with no folder here writes its report elsewhere, or none (a robot of
    another codebase, docs/protocol.md), and is not waited for."""
    folders = [out / "robots" / rid for rid in ids]
    expected = [f / "robot.json" for f in folders if f.is_dir()]
    end = time.monotonic() + timeout
    while time.monotonic() < end and not all(path.exists() for path in expected):
        time.sleep(0.1)


def present_at_end(out: Path, ids: list[str]) -> list[str]:
    """Those of `ids` whose live token the world held at its end (its summary.json's `robots_present_at_end`):
    only they get its `end` and write robot.json on their way out. One gone before the end (killed for good,
    its host lost, paused past the lease) writes none soon, and waiting for it held the merge up to
    ROBOT_REPORT_WAIT for nothing. All of `ids` when the summary does not say (a world of an older version)."""
    written = read_json(out / "summary.json")
    present = written.get("robots_present_at_end") if isinstance(written, dict) else None
    if not isinstance(present, list):
        return list(ids)
    there = {rid for rid in present if isinstance(rid, str)}
    return [rid for rid in ids if rid in there]


def end_progress(progress: Callable[[int, int], None] | None) -> None:
    """End a progress bar's line (swarm.progress.ProgressBar) before a line of the launcher's own."""
    close = getattr(progress, "close", None)
    if close is not None:
        close()


def ticks_done(out: Path) -> int:
    """The last tick written to a run's metrics.csv (0 before the first interval)."""
    try:
        with open(out / "metrics.csv") as fh:
            lines = fh.read().splitlines()
        return int(lines[-1].split(",")[0]) if len(lines) > 1 else 0
    except (OSError, ValueError):
        return 0


def robots_part_status(codes: dict[str, int | None], out: Path) -> int:
    """0 when every robot of a robots part left on the world's end; else one line on why they did not, and 2
    when each found its world running another run (a user mistake: the parts' run flags differ) or its id run by
    another process (a part started twice), else 1."""
    from swarm.robot_service import RUN_MISMATCH, WORLD_LOST
    from swarm.supervisor import IN_USE

    failed = {rid: code for rid, code in codes.items() if code != 0}
    if not failed:
        return 0
    shown = ", ".join(f"{rid} (status {code})" for rid, code in list(failed.items())[:5])
    shown += f" and {len(failed) - 5} more" if len(failed) > 5 else ""
    kinds = set(failed.values())
    if kinds == {RUN_MISMATCH}:
        why = ("the world runs another run: start every part with the same --scenario, --robots, --steps, --seed "
               "and brain flags (the world part's run_config.json has them), and the same version of this code"
               + _what_differed(out / "logs" / f"{next(iter(failed))}.log"))
    elif kinds == {IN_USE}:
        why = ("another process runs as each of them in this swarm already (on another host, or a part started "
               "twice?): stop those, or give these other --ids or another --swarm")
    elif kinds == {WORLD_LOST}:
        why = ("they found no world within --world-timeout: is the world part up, with the same --swarm (their logs "
               "name the swarms whose worlds they saw), and does -e reach it from this "
               "host? (with --tls-dir: does this host's certificate name its address?)")
    else:
        why = f"see {out / 'logs'}/"
    print(f"swarm: error: {len(failed)} of {len(codes)} robots of this part failed: {shown}; {why}", file=sys.stderr)
    return 2 if kinds in ({RUN_MISMATCH}, {IN_USE}) else 1


def _what_differed(log: Path) -> str:
    """What a robot refused for another run found different from the world's run, from its log's line (empty
    when its log does not say: a world of another codebase sends no config to compare)."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return ""
    found = re.search(r"the world runs another run \(run id [^,]*, this robot's [^:]*: (.*)\); stopping", text)
    if found is None or " here, " not in found.group(1):
        return ""
    return f"; what differs, here and in the world's run: {found.group(1)}"


LARGE_MESH = 50  # robots in one host's peer mesh from which swarm run suggests --router (swarm.cli)


def seed_departures(summary: dict[str, Any]) -> list[str]:
    """What can have made a finished lockstep run depart from its seed's trace, the one `swarm sim` gives (empty:
    nothing did). A genome query with no answer leaves a meeting without that peer's state, an act missed at its
    deadline moves a robot with no turn, a robot that left is parked, a robot restarted alone resumes from its
    last save while the world went on, and two processes as one robot act for it in turn; each changes the trace
    unless what it left out changed nothing. A real-time
    run is never its seed's, and a world's own restart (the robots return to its checkpoint) keeps the trace."""
    if summary.get("mode") != "lockstep":
        return []
    counters = summary.get("world_counters") or {}
    robot_restarts = sum(s.get("restarts", 0) for rid, s in (summary.get("supervision") or {}).items()
                         if rid != "world")
    failed = summary.get("genome_queries_failed", 0)
    pairs = sorted((-n, asker, peer) for asker, peers in (summary.get("genome_peers_unanswered") or {}).items()
                   for peer, n in peers.items())  # which pairs: a mesh loses a few, tick after tick
    most = f" (most: {', '.join(f'{asker} asking {peer} {-n}' for n, asker, peer in pairs[:3])})" if pairs else ""
    found = [("genome queries with no answer", failed, most),
             ("acts missed at the deadline", counters.get("acts_missing", 0), ""),
             ("robots that left before the end", counters.get("robots_left", 0), ""),
             ("acts lost with a robot that left", counters.get("acts_lost_robot_left", 0), ""),
             ("robot restarts from a save", robot_restarts, ""),
             # the world takes the first act of a tick, whichever process's (identical copies change nothing)
             ("acts of one robot for one tick that came twice (two processes as one robot?)",
              counters.get("acts_duplicate", 0), "")]
    return [f"{what}: {n}{extra}" for what, n, extra in found if n]


def departures_note(summary: dict[str, Any], mesh_robots: int) -> str | None:
    """One line for the end of `swarm run` when the run departed from its seed (see seed_departures); in a large
    peer mesh on one host, also how to avoid it."""
    found = seed_departures(summary)
    if not found:
        return None
    line = (f"note: this run may not give its seed's trace (the one `swarm sim` gives): {'; '.join(found)} "
            "(summary.json counts them)")
    if summary.get("genome_queries_failed", 0) and mesh_robots >= LARGE_MESH:
        line += (f"; a peer mesh of {mesh_robots} robots on one host loses queries on links Zenoh stops reading "
                 "(docs/deploy.md, \"A large mesh on one host\"): --router does not")
    return line


REALTIME_MISSING_OK = 0.001  # of the acts asked for: the share a real-time run on a quiet machine keeps under


def realtime_note(summary: dict[str, Any]) -> str | None:
    """One line for the end of a real-time `swarm run` whose robots missed acts or whose world fell behind its
    clock (none otherwise): its ticks/s alone read as if all went well."""
    counters = summary.get("world_counters") or {}
    missing, slips = counters.get("acts_missing", 0), counters.get("clock_slips", 0)
    if summary.get("mode") != "realtime" or not (missing or slips):
        return None
    frames = max(1, counters.get("frames_sent", 0))
    found = [f"{missing:,} of {frames:,} actions ({missing / frames:.2%}) missed their tick "
             f"({counters.get('acts_late', 0):,} came late)"] if missing else []
    if slips:
        found.append(f"the world fell behind its clock {slips:,} time{'s' * (slips != 1)} and started it over "
                     f"({counters.get('clock_slipped_ms', 0) / 1e3:.2f} s in all)")
    ms = [summary.get(f"lateness_{p}_ms") for p in ("p50", "p99")]
    found += [f"tick lateness p50 {ms[0]:.1f} ms, p99 {ms[1]:.1f} ms"] if None not in ms else []
    rate = summary.get("steps_per_second")
    line = (f"note: real time at --tick-hz {summary.get('tick_hz')}: {'; '.join(found)}; "
            f"{rate if rate is None else format(rate, '.2f')} ticks/s (summary.json counts them)")
    if missing / frames > REALTIME_MISSING_OK:
        line += "; a lower --tick-hz, fewer robots or a less loaded machine keep up"
    return line


def pace_note(out: Path, tick_hz: float | None, run_id: str | None = None) -> str | None:
    """One line before a `swarm run --resume` at another pace than the run's (its config.json, which the world
    rewrites as it starts): the pace names no run, so it is taken, but the summary then speaks of the new one.
    With `run_id`, only of that run: a folder of another run is refused, and "this run ... carries on" misled."""
    try:
        config = json.loads((out / "config.json").read_text())
        was = config.get("tick_hz") if config.get("mode") == "realtime" else None
        if run_id is not None and config.get("run_id") != run_id:
            return None
    except (OSError, ValueError, AttributeError):
        return None
    if was == tick_hz or not (was is None or isinstance(was, int | float)):
        return None
    ran = "in lockstep" if was is None else f"in real time at --tick-hz {was:g}"
    now = "in lockstep" if tick_hz is None else f"at --tick-hz {tick_hz:g}"
    keep = "leave out --tick-hz" if was is None else f"give --tick-hz {was:g}"
    return f"note: --resume: this run ran {ran} (its config.json) and carries on {now}; {keep} to keep its pace"
