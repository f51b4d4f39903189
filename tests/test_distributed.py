"""The distributed runtime as users run it: real processes, each with its own Zenoh session, on loopback."""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from procs import pid_alive, read_json, running, swarm_cmd, ticks_done, wait_for

pytestmark = pytest.mark.slow

# Timeouts are ceilings for a loaded 2-core CI machine, not expectations; each is far above what it
# takes here idle, so a slow spell makes a test slower, never red.
STARTED = 60  # s until processes.json is written: 7-21 interpreters importing numpy and zenoh (~5 s idle)
TICKING = 120  # s until the first 100-300 ticks are in metrics.csv (~10 s idle, 21 processes on 2 cores)
RUN = 600  # s for a whole 21-process, 2000-tick run (~60 s idle)
SIM = 300  # s for an embedded run or a small distributed one (~5-20 s idle)
SHORT = 60  # s for a short client process: `swarm watch --once`, the independent client, swarm merge


def test_run_equals_sim_over_21_processes(tmp_path: Path) -> None:
    args = ["--scenario", "clean", "--robots", "20", "--steps", "2000", "--seed", "7", "--quiet"]
    sim = subprocess.run(swarm_cmd("sim", *args, "--out", str(tmp_path / "sim")), capture_output=True, timeout=SIM)
    assert sim.returncode == 0, sim.stderr
    run = subprocess.run(swarm_cmd("run", *args, "--out", str(tmp_path / "run")), capture_output=True, timeout=RUN)
    assert run.returncode == 0, run.stderr
    s_sim = json.loads((tmp_path / "sim" / "summary.json").read_text())
    s_run = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s_run["processes"] == 21
    assert s_run["trace_sha256"] == s_sim["trace_sha256"]
    assert s_run["species_sizes"] == s_sim["species_sizes"]
    # every birth, with its parents, as the embedded engine recorded it
    assert (tmp_path / "run" / "lineage.csv").read_text() == (tmp_path / "sim" / "lineage.csv").read_text()
    # genomes went robot to robot: every query made was served by a peer, and the world saw none
    made, served = s_run["genome_queries_made"], s_run["genome_queries_served"]
    assert sum(made.values()) > 0 and sum(made.values()) == sum(served.values())
    assert s_run["genome_queries_failed"] == 0 and s_run["genome_peers_unanswered"] == {}
    assert b"may not give its seed's trace" not in run.stderr  # nothing left out: no note says otherwise
    assert set(s_run["world_received"]) == {"act", "alive"}
    assert all(code == 0 for code in s_run["robot_exit_codes"].values())
    pids = json.loads((tmp_path / "run" / "processes.json").read_text())["pids"]
    assert len(set(pids.values())) == 21  # 21 distinct OS processes
    assert not any(pid_alive(p) for p in pids.values())


def test_a_robot_killed_mid_run_stalls_the_world_at_most_one_deadline(tmp_path: Path) -> None:
    out = tmp_path / "run"
    deadline = 1.0  # seconds; the world waits this long at most for a missing action
    with running("run", "--robots", "8", "--steps", "1500", "--seed", "3", "--deadline", str(deadline),
                 "--restart", "never", "--out", str(out), "--quiet", log=tmp_path / "run.log") as proc:
        procs = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")
        wait_for(lambda: ticks_done(out) >= 300, TICKING, "300 ticks")
        os.kill(procs["pids"]["r05"], signal.SIGKILL)
        assert proc.wait(300) == 0, (tmp_path / "run.log").read_text()
    s = json.loads((out / "summary.json").read_text())
    assert s["ticks_run"] == 1500
    assert s["world_counters"]["robots_left"] == 1
    # one deadline, and 500 ms of the world descheduled mid-tick on a loaded 2-core box (250 ms of slack was one
    # pause of the world in 1500 ticks); a deadline waited twice, or not kept (the 10 s lease, or for ever), fails
    assert s["tick_wait_max_ms"] <= deadline * 1000 + 500
    assert s["robot_exit_codes"]["r05"] == -signal.SIGKILL
    # the world's part of a split run waits for robot.json only from these: one killed for good writes none
    assert s["robots_present_at_end"] == [f"r{i:02d}" for i in range(8) if i != 5]
    # the run went on without r05: the end says it is not the seed's, and why
    assert "may not give its seed's trace" in (tmp_path / "run.log").read_text()
    assert "robots that left before the end: 1" in (tmp_path / "run.log").read_text()


def test_sigterm_stops_every_process_within_5_seconds(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with running("run", "--robots", "6", "--steps", "100000", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log") as proc:
        procs = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 130
        # 5 s: the promise itself
        assert wait_for(lambda: not any(pid_alive(p) for p in procs["pids"].values()), 5, "children to exit")
        assert time.monotonic() - t0 < 5
    # what ran is still merged: the robots' columns, genome counters and the supervision record
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["ticks_run"] >= 100 and set(s["supervision"]) == set(procs["pids"])
    assert s["robots_reporting"] == 6 and len(s["genome_queries_made"]) == 6
    # summed up over the ticks that ran: no zeros padded to --steps in the trace, its mean or its hash
    assert s["steps_run"] == s["final_tick"] >= 100 and s["steady_dirt_per_cell"] > 1
    assert np.load(out / "trace.npy").size == s["final_tick"]


def test_a_world_stopped_from_outside_ends_the_run_as_interrupted_not_finished(tmp_path: Path) -> None:
    """An admin's `kill` or a service stop of the world alone: it checkpoints and leaves cleanly, but the
    run is not done, and must not be reported (exit 0, plots, `interrupted: false`) as if it were."""
    out = tmp_path / "run"
    with running("run", "--robots", "3", "--steps", "100000", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log") as proc:
        procs = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        os.kill(procs["pids"]["world"], signal.SIGTERM)
        assert proc.wait(SHORT) == 130
    said = (tmp_path / "run.log").read_text()
    assert "the world left at tick" in said and "stopped from outside this run" in said and "--resume" in said
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and 100 <= s["final_tick"] < 100000 and not (out / "dirt.png").exists()


def test_resume_refuses_a_damaged_world_checkpoint_in_one_line_before_it_starts_a_process(tmp_path: Path) -> None:
    """Not a world that starts over at tick 0 beside robots resuming their evolved brains."""
    args = ["--robots", "2", "--steps", "100", "--out", str(tmp_path / "run")]
    subprocess.run(swarm_cmd("run", *args, "--quiet"), check=True, capture_output=True, timeout=SIM)
    (tmp_path / "run" / "world_done.json").unlink()
    (tmp_path / "run" / "world_checkpoint.npz").write_text("xx")
    logs_before = {p: p.stat().st_mtime for p in (tmp_path / "run" / "logs").iterdir()}
    r = subprocess.run(swarm_cmd("run", *args, "--resume"), capture_output=True, text=True, timeout=SHORT)
    # the world's own status for it (UNRESUMABLE), as `swarm world --resume` below exits with
    assert r.returncode == 5 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cannot resume:" in r.stderr and "world_checkpoint.npz is damaged (is not a state file" in r.stderr
    assert {p: p.stat().st_mtime for p in (tmp_path / "run" / "logs").iterdir()} == logs_before  # nothing ran
    # the world alone (as its systemd unit runs it): at once, with the status its unit does not restart,
    # and before it clears a result
    world = subprocess.run(swarm_cmd("world", "--run-config", str(tmp_path / "run" / "run_config.json"), "--out",
                                     str(tmp_path / "run"), "--resume", "-l", "tcp/127.0.0.1:0"),
                           capture_output=True, text=True, timeout=SHORT)
    assert world.returncode == 5 and "cannot resume:" in world.stderr and "Traceback" not in world.stderr
    assert (tmp_path / "run" / "summary.json").exists() and (tmp_path / "run" / "trace.npy").exists()


CLIENT = textwrap.dedent('''
    # An independent client, written from docs/protocol.md alone: plain zenoh and msgpack.
    import json, sys, time
    import msgpack, zenoh
    endpoint, swarm = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    frames = []
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"asico/{swarm}/observe/world",
                                         lambda s: frames.append(msgpack.unpackb(s.payload.to_bytes())))
        end = time.time() + 30
        while not frames and time.time() < end:
            time.sleep(0.05)
        frame = frames[0]
        replies = []
        # the first frame comes over the link to the world; r02's queryable only once a link to r02 is up too, and
        # a query with no route yet ends at once with no reply: asked again, for up to 30 s (a loaded machine)
        end = time.time() + 30
        while not replies and time.time() < end:
            for reply in session.get(f"asico/{swarm}/robot/r02/genome", timeout=5):
                if reply.ok is not None:
                    replies.append(msgpack.unpackb(reply.ok.payload.to_bytes()))
            if not replies:
                time.sleep(0.1)  # s between two tries: a link takes ~0.2 s to come up idle
        sub.undeclare()
    g = replies[0]["genome"]
    print(json.dumps({"v": frame["v"], "t": frame["t"], "tick": frame["tick"], "robots": len(frame["robots"]),
                      "reply_t": replies[0]["t"], "robot": replies[0]["robot"], "dtype": g["dtype"],
                      "shape": g["shape"], "bytes": len(g["data"])}))
''')


def test_an_independent_client_reads_the_observer_stream_and_a_genome(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (tmp_path / "client.py").write_text(CLIENT)
    with running("run", "--robots", "5", "--steps", "100000", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log"):
        procs = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        r = subprocess.run([sys.executable, str(tmp_path / "client.py"), procs["endpoint"], procs["swarm"]],
                           capture_output=True, text=True, timeout=SHORT, cwd=tmp_path)
        # --run: the endpoint and swarm from the run's processes.json, as a user would point at a run
        view = subprocess.run(swarm_cmd("watch", "--run", str(out), "--once", "--interval", "1"),
                              capture_output=True, text=True, timeout=SHORT)
    assert r.returncode == 0, r.stderr
    assert view.returncode == 0 and "robots 5/5 live" in view.stdout and "r04" in view.stdout
    got = json.loads(r.stdout)
    assert (got["v"], got["t"], got["robots"], got["reply_t"], got["robot"]) == (1, "world", 5, "public", "r02")
    assert got["dtype"] == "<f8" and got["bytes"] == 8 * got["shape"][0]


def test_real_time_mode_ticks_at_the_requested_rate_and_reports_lateness(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    r = subprocess.run(swarm_cmd("run", "--robots", "5", "--steps", "100", "--tick-hz", "20", "--out", str(out),
                                 "--quiet"), capture_output=True, text=True, timeout=SIM)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "realtime" and s["ticks_run"] == 100
    assert s["steps_per_second"] <= 20 * 1.05  # real time never runs ahead of the clock
    assert 0 <= s["missing_fraction"] <= 1 and s["lateness_p99_ms"] >= s["lateness_p50_ms"] >= 0
    assert s["world_counters"]["acts"] + s["world_counters"]["acts_missing"] >= 5 * 100 * 0.9


def test_run_through_a_local_router_equals_sim(tmp_path: Path) -> None:
    """--router: the world and every robot are clients of one Zenoh router (no peer mesh), same result.

    Two zones with affinity on (the scenario's default): the zone input and the affinity factor go
    over the wire too, where the 21-process test's single task runs without affinity."""
    # seed 21: the tool groups reach 3 and 3 at tick 300 and stay (split_tick 300; the world alone knows no tools)
    args = ["--scenario", "two-zones-adjacent", "--robots", "6", "--steps", "400", "--seed", "21", "--quiet"]
    sim = swarm_cmd("sim", *args, "--out", str(tmp_path / "sim"))
    subprocess.run(sim, check=True, capture_output=True, timeout=SIM)
    run = subprocess.run(swarm_cmd("run", "--router", *args, "--out", str(tmp_path / "run")), capture_output=True,
                         text=True, timeout=SIM)
    assert run.returncode == 0, run.stderr
    s_run = json.loads((tmp_path / "run" / "summary.json").read_text())
    s_sim = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert s_run["trace_sha256"] == s_sim["trace_sha256"]
    assert s_run["split_tick"] == s_sim["split_tick"] == 300 and s_run["tool_counts"] == s_sim["tool_counts"]
    tools = [[(r["robots_sweep"], r["robots_vacuum"])
              for r in csv.DictReader((tmp_path / part / "metrics.csv").read_text().splitlines())]
             for part in ("run", "sim")]
    assert tools[0] == tools[1] and all(int(a) + int(b) == 6 for a, b in tools[0])
    assert s_run["processes"] == 8 and s_run["supervision"]["router"]["restarts"] == 0
    assert s_run["genome_queries_failed"] == 0
    # swarm merge: the robots' folders gathered later (hosts without a shared file system) fill the run in
    robots = tmp_path / "run" / "robots"
    robots.rename(tmp_path / "elsewhere")
    assert subprocess.run(swarm_cmd("merge", str(tmp_path / "run")), capture_output=True).returncode == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["robots_reporting"] == 0
    (tmp_path / "elsewhere").rename(robots)
    assert subprocess.run(swarm_cmd("merge", str(tmp_path / "run")), capture_output=True).returncode == 0
    merged = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert merged["robots_reporting"] == 6 and merged["species_sizes"] == s_sim["species_sizes"]
    ends = [np.load(tmp_path / part / "genomes_end.npz") for part in ("run", "sim")]
    for name in ("genome", "utility", "tool", "species"):
        np.testing.assert_array_equal(ends[0][name], ends[1][name])
    # an interval a robot did not report (it was down) says nothing of the split: without r00's last rows
    # the last interval has a tool group of 2, and only the intervals all six reported count
    status = robots / "r00" / "status.jsonl"
    kept = status.read_text()
    status.write_text("".join(line + "\n" for line in kept.splitlines() if json.loads(line)["tick"] != 400))
    assert subprocess.run(swarm_cmd("merge", str(tmp_path / "run")), capture_output=True).returncode == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["split_tick"] == 300
    status.write_text(kept)
    # a robot folder of another run (another seed, say) copied in by mistake is left out, and named
    info_path = robots / "r03" / "robot.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "run": "0123456789abcdef"}))
    m = subprocess.run(swarm_cmd("merge", str(tmp_path / "run")), capture_output=True, text=True)
    assert m.returncode == 0 and "left out 1 robot folders of another run (r03)" in m.stderr
    merged = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert merged["robots_reporting"] == 5 and merged["robots_of_another_run"] == ["r03"]


def test_a_live_watch_ends_when_its_run_stops_before_its_end(tmp_path: Path) -> None:
    """A stopped run writes no world_done.json: the watch must see that no process holds the folder any
    more, say where the run stopped, and exit, not redraw a stale view for ever."""
    out = tmp_path / "run"
    with running("run", "--robots", "3", "--steps", "100000", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log") as proc:
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        with open(tmp_path / "watch.log", "wb") as log:
            view = subprocess.Popen(swarm_cmd("watch", "--run", str(out), "--interval", "0.5"), stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_for(lambda: "robots 3/3 live" in (tmp_path / "watch.log").read_text(), SHORT, "the first view")
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(SHORT) == 130
            assert view.wait(SHORT) == 0  # HINT_AFTER (3 s) without a frame, then the folder's locks are free
        finally:
            if view.poll() is None:
                os.killpg(view.pid, signal.SIGKILL)
    said = (tmp_path / "watch.log").read_text().strip().splitlines()[-1]
    final = json.loads((out / "summary.json").read_text())["final_tick"]
    assert said == (f"the run in {out}/ stopped at tick {final}, before its end; `swarm run --resume` with its "
                    "flags carries it on"), said


def test_watch_run_follows_a_swarm_over_mutual_tls(tmp_path: Path) -> None:
    """`swarm watch --run DIR` on a --tls-dir run: it presents the CA folder's `watch` identity over TLS."""
    ca, out = tmp_path / "tls", tmp_path / "run"
    deploy = Path(__file__).resolve().parent.parent / "deploy"
    subprocess.run(["bash", str(deploy / "make-test-ca.sh"), str(ca), "3"], check=True, capture_output=True,
                   timeout=SHORT)
    with running("run", "--tls-dir", str(ca), "--robots", "3", "--steps", "100000", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log"):
        wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        view = subprocess.run(swarm_cmd("watch", "--run", str(out), "--once", "--interval", "1"),
                              capture_output=True, text=True, timeout=SHORT)
    assert view.returncode == 0, view.stderr
    assert "robots 3/3 live" in view.stdout


def test_an_interrupted_run_resumed_gives_the_trace_of_an_uninterrupted_one(tmp_path: Path) -> None:
    """Ctrl-C in the middle, then `swarm run --resume` with the same flags: the world carries on from
    the checkpoint it wrote when stopped, each robot from its saved brain, and the whole run's trace,
    lineage and metrics equal `swarm sim`'s. --resume refuses a folder of another run, or of none."""
    # 20 robots: a stop that caught a robot mid-tick spoiled the resumed trace in 4 runs of 4 (at 5 robots, one in two)
    args = ["--robots", "20", "--steps", "3000", "--seed", "7", "--quiet"]
    out = tmp_path / "run"
    subprocess.run(swarm_cmd("sim", *args, "--out", str(tmp_path / "sim")), check=True, capture_output=True,
                   timeout=SIM)
    with running("run", *args, "--out", str(out), log=tmp_path / "first.log") as proc:
        wait_for(lambda: ticks_done(out) >= 1000, TICKING, "1000 ticks")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(SHORT) == 130
    first = json.loads((out / "summary.json").read_text())
    assert first["interrupted"] and 1000 <= first["steps_run"] < 3000
    again = subprocess.run(swarm_cmd("run", *args, "--out", str(out), "--resume"), capture_output=True, text=True,
                           timeout=SIM)
    assert again.returncode == 0, again.stderr
    s_run, s_sim = (json.loads((tmp_path / part / "summary.json").read_text()) for part in ("run", "sim"))
    assert s_run["steps_run"] == 3000 and not s_run["interrupted"] and s_run["world_resumes"] == 1
    assert s_run["trace_sha256"] == s_sim["trace_sha256"]
    for name in ("lineage.csv", "metrics.csv"):
        assert (out / name).read_text() == (tmp_path / "sim" / name).read_text(), name
    other = subprocess.run(swarm_cmd("run", "--robots", "20", "--steps", "3000", "--seed", "4", "--out", str(out),
                                     "--resume"), capture_output=True, text=True, timeout=SHORT)
    assert other.returncode == 2 and "holds another run" in other.stderr and "Traceback" not in other.stderr
    none = subprocess.run(swarm_cmd("run", *args, "--out", str(tmp_path / "empty"), "--resume"), capture_output=True,
                          text=True, timeout=SHORT)
    assert none.returncode == 2 and "holds no run to resume" in none.stderr and not (tmp_path / "empty").exists()


def test_a_robot_process_never_loads_numba(tmp_path: Path) -> None:
    """numba is the embedded engine's and the world's (about 55 MB of resident memory more): a robot process
    runs the same arithmetic in plain Python. Read from the live process's memory map once it has stepped its
    brain (its warm-up) and opened its session."""
    with running("robot", "--id", "r00", "--robots", "2", "--state-dir", str(tmp_path), "--world-timeout", "30",
                 "-l", "tcp/127.0.0.1:0", log=tmp_path / "robot.log") as proc:
        # its first status row is written once it has stepped its brain (the warm-up) and waited for its links, about
        # 1.5 s after zenoh's library is mapped: a fixed second after that mapping missed what the robot loads later
        # (a numba import for that first row passed so)
        wait_for(lambda: (tmp_path / "status.jsonl").exists(), STARTED, "the robot's first status row")
        mapped = Path(f"/proc/{proc.pid}/maps").read_text()
        assert proc.poll() is None, (tmp_path / "robot.log").read_text()
    assert "numpy" in mapped and "numba" not in mapped and "llvmlite" not in mapped


def test_swarm_run_hands_persist_every_to_its_robots(tmp_path: Path) -> None:
    """--persist-every 10 over 300 ticks: 30 saves a robot at least; at the default 50 it makes 6, and
    a few more at births, the world's checkpoints and the way out."""
    out = tmp_path / "run"
    r = subprocess.run(swarm_cmd("run", "--robots", "2", "--steps", "300", "--persist-every", "10", "--quiet",
                                 "--out", str(out)), capture_output=True, text=True, timeout=SIM)
    assert r.returncode == 0, r.stderr
    saves = {rid: read_json(out / "robots" / rid / "robot.json")["saves"] for rid in ("r00", "r01")}
    assert all(n >= 30 for n in saves.values()), saves
