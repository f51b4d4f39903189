"""CI smoke runs of the benchmarks: they must run and print their tables; speed is not asserted here
(a noisy 2-core machine would make that flaky). The figures come from the full runs in the README."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_embedded_bench_prints_steps_per_second():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_embedded.py"), "--robots", "20,100",
                        "--steps", "200"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines()[1:]]
    assert [row[0] for row in rows] == ["20", "100"] and all(float(row[3]) > 0 for row in rows)


@pytest.mark.slow
def test_distributed_bench_prints_both_harnesses(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_distributed.py"), "--robots", "5",
                        "--ticks", "200", "--topologies", "mesh,router", "--repeat", "2", "--json", "rows.json"],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines()[1:]]
    assert [row[:2] for row in rows] == [["5", "mesh"], ["5", "router"]]
    assert all(float(row[2]) > 0 and float(row[3]) > 0 for row in rows)
    saved = json.loads((tmp_path / "rows.json").read_text())
    for row in saved:  # two alternated pairs each, and the reported figures are their median runs
        assert len(row["bare_runs"]) == 2 and len(row["full_runs"]) == 2 and len(row["pair_ratios"]) == 2
        assert row["bare_steps_per_second"] == max(row["bare_runs"])  # the upper median of two
        assert row["steps_per_second"] in row["full_runs"]


@pytest.mark.slow
def test_the_ladder_prints_every_rung_from_bare_harness_to_full_runtime(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_ladder.py"), "--robots", "3", "--ticks", "100",
                        "--repeat", "1", "--json", "ladder.json"], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rungs = json.loads((tmp_path / "ladder.json").read_text())
    assert [g["rung"] for g in rungs][0] == "bare harness" and rungs[-1]["rung"] == "full runtime"
    assert len(rungs) == 7 and all(g["steps_per_second"] > 0 for g in rungs)
    assert rungs[0]["added_ms_per_tick"] is None and all(g["added_ms_per_tick"] is not None for g in rungs[1:])
    assert len(r.stdout.splitlines()) == 1 + len(rungs)


def test_the_bare_harness_refuses_the_runtimes_world_without_real_acts():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "bare_harness.py"), "--work", "brain", "--real-world"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "use --work act or save" in r.stderr and "Traceback" not in r.stderr
