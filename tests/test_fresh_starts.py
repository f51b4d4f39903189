"""Fresh starts into a used folder. A `swarm run` started without --resume into the folder of this very run,
stopped before its end: it starts over from tick 0, and says so (run again with the same flags after a Ctrl-C or a
crash, it had cleared the run's checkpoint and every robot's saves without a word). A `swarm sim` there takes the
distributed run's world files with its results."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from procs import swarm_cmd

from swarm.params import BrainParams
from swarm.runconfig import RunSpec
from swarm.world_files import CHECKPOINT, DONE, MEMBERSHIP, WORLD_JOURNAL, note_stopped_run
from worldsim.scenario import Scenario


def stopped_run(out: Path, run_id: str, final_tick: int | None = 2383) -> None:
    """The world's files a run stopped mid-way leaves: its checkpoint (naming its run) and its summary."""
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / CHECKPOINT, **{"node.meta": np.array(json.dumps({"run": run_id}))})
    if final_tick is not None:
        (out / "summary.json").write_text(json.dumps({"final_tick": final_tick}))


@pytest.fixture
def spec(clean: Scenario) -> RunSpec:
    return RunSpec(clean.with_overrides(robots=3), BrainParams(), 1, 40_000)


def test_a_stopped_run_started_afresh_is_noted_with_its_tick(spec: RunSpec, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    stopped_run(tmp_path, spec.run_id)
    note_stopped_run(tmp_path, spec.run_id, spec.steps)
    err = capsys.readouterr().err
    assert "held this run, stopped at tick 2383 of 40000; started without --resume, it starts over" in err
    assert "`--resume` carries a stopped run on" in err and err.count("\n") == 1


@pytest.mark.parametrize("case", ["another run", "finished", "no checkpoint"])
def test_no_note_where_there_is_nothing_of_this_run_to_carry_on(case: str, spec: RunSpec, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    stopped_run(tmp_path, "0123456789abcdef" if case == "another run" else spec.run_id)
    if case == "finished":
        (tmp_path / DONE).write_text(json.dumps({"run": spec.run_id, "final_tick": 40_000}))
    if case == "no checkpoint":
        (tmp_path / CHECKPOINT).unlink()
    note_stopped_run(tmp_path, spec.run_id, spec.steps)
    assert capsys.readouterr().err == ""


def test_a_stopped_run_without_a_readable_summary_is_noted_without_a_tick(spec: RunSpec, tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    stopped_run(tmp_path, spec.run_id, final_tick=None)  # a power loss: no summary written
    note_stopped_run(tmp_path, spec.run_id, spec.steps)
    assert "held this run, stopped; started without --resume" in capsys.readouterr().err


def test_a_sim_into_a_distributed_runs_folder_takes_its_world_files_too(tmp_path: Path) -> None:
    """They stayed beside the sim's results: `swarm run --resume` of the folder would then take up the old run's
    checkpoint under the sim's summary and trace."""
    out = tmp_path / "run"
    stopped_run(out, "0123456789abcdef")
    for name in (DONE, MEMBERSHIP, WORLD_JOURNAL, "run_config.json", "processes.json"):
        (out / name).write_text("{}")
    r = subprocess.run(swarm_cmd("sim", "--robots", "3", "--steps", "20", "--out", str(out), "--quiet"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    left = {CHECKPOINT, DONE, MEMBERSHIP, WORLD_JOURNAL, "run_config.json", "processes.json"} & \
        {p.name for p in out.iterdir()}
    assert left == set() and (out / "summary.json").exists()
    again = subprocess.run(swarm_cmd("run", "--robots", "3", "--steps", "20", "--out", str(out), "--resume"),
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "holds no run to resume" in again.stderr, again.stderr
