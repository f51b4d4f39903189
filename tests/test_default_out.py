"""The default output folder: one run never clears another run's results, and the same run (a resume,
the parts of one split run, a world given the run's config file) always finds the same folder."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarm.cli_parser import build_parser
from swarm.runargs import default_out, default_sweep_out, resolve_run
from swarm.runconfig import RunSpec, load_run_config


def folder(*flags: str) -> Path:
    return resolve_run(build_parser().parse_args(["sim", *flags]))[3]


def test_the_scenarios_own_run_keeps_the_short_name() -> None:
    assert folder() == Path("runs/clean-evolve-s1")
    assert folder("--seed", "3", "--affinity", "off") == Path("runs/clean-evolve-s3")  # clean's affinity is off
    assert folder("--robots", "20", "--steps", "8000") == Path("runs/clean-evolve-s1")  # clean's own numbers


@pytest.mark.parametrize("flags", [
    ("--robots", "6"), ("--steps", "50"), ("--param", "max_age=800"), ("--affinity", "on"), ("--policy", "random"),
    ("--scenario", "two-zones-separate"), ("--robots", "6", "--param", "max_age=800"),
])
def test_each_flag_that_changes_the_run_changes_the_folder(flags: tuple[str, ...]) -> None:
    others = {folder(*f) for f in [(), ("--robots", "6"), ("--steps", "50"), ("--param", "max_age=800"),
                                   ("--affinity", "on"), ("--policy", "random"),
                                   ("--scenario", "two-zones-separate"), ("--robots", "6", "--param", "max_age=800")]
              if f != flags}
    assert folder(*flags) not in others and folder(*flags) == folder(*flags)


def test_a_run_config_file_names_the_folder_its_flags_name(tmp_path: Path) -> None:
    for flags in [(), ("--robots", "6", "--steps", "50"), ("--param", "max_age=800"),
                  ("--scenario", "two-zones-separate", "--steps", "100")]:
        args = build_parser().parse_args(["run", *flags])
        scenario, params, steps, out = resolve_run(args, suffix="-distributed")
        path = tmp_path / "config.json"
        path.write_text(json.dumps(RunSpec(scenario, params, args.seed, steps).to_config("distributed")))
        spec = load_run_config(path)
        assert default_out(spec.scenario, spec.params, spec.seed, spec.steps, "-distributed") == out


def test_a_scenario_file_is_told_from_the_shipped_one_of_its_name_by_what_it_holds(tmp_path: Path) -> None:
    shipped = (Path(__file__).parents[1] / "worldsim" / "scenarios" / "clean.toml").read_text()
    path = tmp_path / "clean.toml"  # named like the shipped one
    path.write_text(shipped.replace("robots = 20", "robots = 21"))
    assert folder("--scenario", str(path)) == folder("--robots", "21")  # the same run: the same folder
    path.write_text(shipped.replace("width = 44", "width = 40"))  # another arena
    assert folder("--scenario", str(path)).name.startswith("clean-evolve-x")


def test_two_sims_that_differ_keep_both_results(tmp_path: Path) -> None:
    for robots in ("3", "4"):
        r = subprocess.run([sys.executable, "-m", "swarm.cli", "sim", "--robots", robots, "--steps", "20", "--quiet"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
    kept = {p.name: json.loads((p / "config.json").read_text())["robots"] for p in (tmp_path / "runs").iterdir()}
    assert kept == {"clean-evolve-r3-n20-s1": 3, "clean-evolve-r4-n20-s1": 4}


def test_a_scenario_file_with_more_robots_than_the_shipped_arena_holds_is_just_another_run(tmp_path: Path) -> None:
    shipped = (Path(__file__).parents[1] / "worldsim" / "scenarios" / "clean.toml").read_text()
    path = tmp_path / "clean.toml"  # the shipped name, an arena of 100 x 100 for 1000 robots
    path.write_text(shipped.replace("width = 44", "width = 100").replace("height = 36", "height = 100")
                    .replace("robots = 20", "robots = 1000"))
    assert folder("--scenario", str(path)).name.startswith("clean-evolve-r1000-x")  # not "do not fit" (rc 2)


def test_the_parts_of_a_real_time_run_find_one_folder_though_only_the_worlds_is_given_the_pace() -> None:
    def run_folder(*flags: str) -> Path:
        return resolve_run(build_parser().parse_args(["run", *flags]), suffix="-distributed")[3]

    world = run_folder("--only", "world", "--robots", "3", "--tick-hz", "50")
    assert world == run_folder("--only", "robots", "--robots", "3") == Path("runs/clean-evolve-r3-s1-distributed")


def test_a_world_given_its_run_by_flags_looks_for_no_folder_of_swarm_sim(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from swarm.processes import spec_from_args

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "clean-evolve-s1").mkdir(parents=True)  # a sim's folder, under the shorter name
    args = build_parser().parse_args(["world", "--robots", "3", "--resume"])
    spec_from_args(args)
    assert capsys.readouterr().err == ""  # no "carrying on in runs/clean-evolve-s1": a sim is not resumed


def test_a_resume_finds_a_run_started_under_the_folder_name_before(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["run", "--robots", "6", "--resume"])
    assert resolve_run(args, suffix="-distributed")[3] == Path("runs/clean-evolve-r6-s1-distributed")
    before = tmp_path / "runs" / "clean-evolve-s1-distributed"  # the name before
    before.mkdir(parents=True)
    scenario, params, steps, _ = resolve_run(args, suffix="-distributed")
    (before / "run_config.json").write_text(json.dumps({"run_id": RunSpec(scenario, params, 1, steps).run_id}))
    assert resolve_run(args, suffix="-distributed")[3] == Path("runs/clean-evolve-s1-distributed")
    assert "carrying on in runs/clean-evolve-s1-distributed" in capsys.readouterr().err
    (tmp_path / "runs" / "clean-evolve-r6-s1-distributed").mkdir()  # once the new one is there, it wins
    assert resolve_run(args, suffix="-distributed")[3] == Path("runs/clean-evolve-r6-s1-distributed")
    (tmp_path / "runs" / "clean-evolve-r6-s1-distributed").rmdir()
    fresh = build_parser().parse_args(["run", "--robots", "6"])  # and only a resume looks for the old name
    assert resolve_run(fresh, suffix="-distributed")[3] == Path("runs/clean-evolve-r6-s1-distributed")


@pytest.mark.parametrize("command", ["run", "world"])
def test_a_resume_leaves_the_short_name_alone_when_it_holds_another_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: str) -> None:
    """The short name is also the default folder of the scenario's own run: a resume of another run (here
    6 robots) that was never started must not carry on there, or its world would clear that run's results."""
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "runs" / "clean-evolve-s1-distributed"
    own.mkdir(parents=True)
    scenario, params, steps, _ = resolve_run(build_parser().parse_args(["run"]), suffix="-distributed")
    (own / "config.json").write_text(json.dumps({"run_id": RunSpec(scenario, params, 1, steps).run_id}))
    (own / "run_config.json").write_text("{not json")  # a damaged one names no run either
    args = build_parser().parse_args([command, "--robots", "6", "--resume"])
    scenario, params, steps, _ = resolve_run(args, find_out=False)
    out = default_out(scenario, params, 1, steps, "-distributed", resume=True)
    assert out == Path("runs/clean-evolve-r6-s1-distributed")
    assert "carrying on" not in capsys.readouterr().err


def sweep_folder(*flags: str) -> Path:
    scenario, params, steps, _ = resolve_run(build_parser().parse_args(["sweep", *flags]), find_out=False)
    return default_sweep_out(scenario, params, steps)


def test_a_sweep_of_another_configuration_gets_another_folder() -> None:
    """Sweeps of 2 and 3 robots shared one folder, and the second was refused: give --out."""
    assert sweep_folder() == Path("runs/sweep-clean-evolve-affinity-off")
    assert sweep_folder("--affinity", "on") == Path("runs/sweep-clean-evolve-affinity-on")  # named: no hash
    assert sweep_folder("--robots", "3", "--steps", "50") == Path("runs/sweep-clean-evolve-affinity-off-r3-n50")
    assert sweep_folder("--param", "max_age=800").name.startswith("sweep-clean-evolve-affinity-off-x")
    assert len({sweep_folder(*f) for f in [(), ("--robots", "3"), ("--param", "max_age=800"), ("--policy", "random"),
                                           ("--scenario", "two-zones-separate")]}) == 5


def test_a_scenario_files_name_stays_one_part_of_the_folder_name(tmp_path: Path) -> None:
    """A `name` of "../../../tmp/x" wrote the run outside runs/, and "" gave a folder named -evolve-…."""
    for name, part in (("../../../tmp/x", "tmp_x"), ("", "scenario"), ("a b", "a_b")):
        path = tmp_path / "s.toml"
        path.write_text(f'name = "{name}"\nrobots = 2\n')
        out = folder("--scenario", str(path))
        assert out.parent == Path("runs") and out.name.startswith(f"{part}-evolve-"), out


def test_a_resume_carries_on_with_the_runs_own_log_every(tmp_path: Path) -> None:
    """--log-every is no part of the run id: a resume given another one wrote it into config.json while the
    world's rows went on at the run's own. The run's own is what a resume carries on with."""
    from swarm.launcher import _check_resumable

    spec = RunSpec(*resolve_run(build_parser().parse_args(["run"]), find_out=False)[:2], 1, 8000, log_every=300)
    config = tmp_path / "run_config.json"
    config.write_text(json.dumps(RunSpec(spec.scenario, spec.params, 1, 8000).to_config("distributed")))
    assert _check_resumable(config, spec) == 100
    config.write_text(json.dumps({**json.loads(config.read_text()), "log_every": "often"}))  # a hand's
    assert _check_resumable(config, spec) == 300


def test_a_resume_finds_a_run_whose_folder_took_the_scenarios_name_as_it_was(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Folders written before a scenario's name was made one part of a name keep its spaces: a resume of such
    a run carries on there, not in a fresh folder, which would fork it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text('name = "my arena"\nrobots = 2\n')
    args = build_parser().parse_args(["run", "--scenario", "s.toml", "--resume"])
    fresh = resolve_run(args, suffix="-distributed")[3]
    assert fresh is not None and fresh.name.startswith("my_arena-evolve-")
    before = Path("runs") / fresh.name.replace("my_arena", "my arena")
    before.mkdir(parents=True)
    scenario, params, steps, _ = resolve_run(args, find_out=False)
    (before / "run_config.json").write_text(json.dumps({"run_id": RunSpec(scenario, params, 1, steps).run_id}))
    assert resolve_run(args, suffix="-distributed")[3] == before
    assert f"carrying on in {before}" in capsys.readouterr().err
