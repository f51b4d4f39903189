"""A robot's lineage in swarm.births_log: appended once, named by its saves, never rewritten."""

import json
from pathlib import Path

import numpy as np
import pytest
from memnodes import lone_robot

from swarm.births_log import BIRTHS_LOG, LINEAGE_KEY, BirthsLog, births_count
from swarm.brain import Birth
from swarm.persist import StateError
from swarm.robot_files import brain_slots
from swarm.robot_service import RobotNode
from worldsim.scenario import Scenario


def births(n: int, start: int = 0, parent: str = "r0.0") -> list[Birth]:
    return [Birth(10 * i, 0, i + 1, (parent, f"r{i % 3}.{i}")) for i in range(start, start + n)]


def saved(mark: np.ndarray) -> dict[str, np.ndarray]:
    return {LINEAGE_KEY: mark}


def test_each_save_finds_its_own_births_and_a_save_stays_the_same_size(tmp_path: Path) -> None:
    log = BirthsLog(tmp_path)
    lineage = births(3)
    first = log.mark(lineage)
    lineage += births(200, start=3)
    second = log.mark(lineage)
    assert log.mark(lineage) == second  # nothing new: nothing appended
    again = BirthsLog(tmp_path)  # another process: from the log
    assert again.read(saved(first), [])[0] == lineage[:3]
    assert again.read(saved(second), [])[0] == lineage
    assert log.read(saved(first), lineage)[0] == lineage[:3]  # this one's chain: from memory
    assert births_count(saved(second)) == 203


def test_a_return_to_an_older_save_chains_from_it_and_the_newer_one_still_reads(tmp_path: Path) -> None:
    """A world replaying from its checkpoint sends the robot back to an older state, whose future differs."""
    log = BirthsLog(tmp_path)
    common, other = births(5), births(4, start=5, parent="r9.9")
    old = log.mark(common)
    abandoned = log.mark(common + other)
    found = log.read(saved(old), common + other)
    assert found is not None and found[0] == common
    log.take_up(found[1])
    replayed = common + births(6, start=5, parent="r7.7")
    new = log.mark(replayed)
    reader = BirthsLog(tmp_path)
    assert reader.read(saved(new), [])[0] == replayed
    assert reader.read(saved(abandoned), [])[0] == common + other  # overwritten: never
    assert log.read(saved(abandoned), replayed)[0] == common + other  # not on this chain: from the log


def test_a_line_cut_short_by_a_crash_goes_and_the_next_births_chain_on(tmp_path: Path) -> None:
    log = BirthsLog(tmp_path)
    mark = log.mark(births(4))
    log.close()
    with open(tmp_path / BIRTHS_LOG, "ab") as fh:
        fh.write(b"4\t0123")  # the append that a save never named
    resumed = BirthsLog(tmp_path)
    found = resumed.read(saved(mark), [])
    assert found is not None
    resumed.take_up(found[1])
    longer = resumed.mark(births(7))
    assert BirthsLog(tmp_path).read(saved(longer), [])[0] == births(7)
    assert (tmp_path / BIRTHS_LOG).read_bytes().count(b"\n") == 7 and (tmp_path / BIRTHS_LOG).read_bytes()[-1:] == b"\n"


@pytest.mark.parametrize("damage", ["changed", "nested", "long", "binary"])
def test_a_log_that_lacks_a_named_birth_is_a_state_error_naming_it(tmp_path: Path, damage: str) -> None:
    log = BirthsLog(tmp_path)
    mark = log.mark(births(3))
    lines = (tmp_path / BIRTHS_LOG).read_text().splitlines(keepends=True)
    parts = lines[1].split("\t")
    bad = {"changed": "\t".join([*parts[:4], str(int(parts[4]) + 1), *parts[5:]]),  # no longer its hash
           "nested": "\t".join([*parts[:7], "[" * 100_000, parts[8]]),
           "long": "\t".join([*parts[:7], '"' + "x" * 10_000 + '"', parts[8]]),
           "binary": "\x00\xff\t" * 20 + "\n"}[damage]
    (tmp_path / BIRTHS_LOG).write_text(lines[0] + bad + lines[2])
    with pytest.raises(StateError, match=f"{BIRTHS_LOG} lacks birth"):
        BirthsLog(tmp_path).read(saved(mark), [])


def test_a_missing_log_is_a_state_error_naming_it(tmp_path: Path) -> None:
    mark = BirthsLog(tmp_path).mark(births(2))
    (tmp_path / BIRTHS_LOG).unlink()
    with pytest.raises(StateError, match=f"{BIRTHS_LOG} is missing"):
        BirthsLog(tmp_path).read(saved(mark), [])


def test_a_peers_name_with_a_tab_or_newline_stays_on_its_line(tmp_path: Path) -> None:
    odd = [Birth(5, 0, 1, ("r0.0", "x\ty\nz"))]
    mark = BirthsLog(tmp_path).mark(odd)
    assert BirthsLog(tmp_path).read(saved(mark), [])[0] == odd


def test_a_log_deleted_under_the_robot_is_made_again_with_the_whole_lineage(tmp_path: Path) -> None:
    folder = tmp_path / "r00"
    log = BirthsLog(folder)
    log.mark(births(3))
    for path in folder.iterdir():  # rm -rf of the state folder while the robot runs
        path.unlink()
    folder.rmdir()
    mark = log.mark(births(5))
    assert BirthsLog(folder).read(saved(mark), [])[0] == births(5)


def test_a_robots_saves_name_their_births_and_resume_them(clean: Scenario, tmp_path: Path) -> None:
    node, _ = lone_robot(clean, world_timeout=60)
    node.cfg.state_dir = tmp_path
    node.slots, node.births_log = brain_slots(tmp_path), BirthsLog(tmp_path)
    node.brains.births = births(2)
    node.persist()
    size = (tmp_path / "brain-a.state").stat().st_size
    node.brains.births = births(500)
    node.persist()
    node.persist()
    # the lineage grew by 498 births, the save by the digits of its count (in the state before: 18 KB)
    assert (tmp_path / "brain-a.state").stat().st_size - size < 64
    state = brain_slots(tmp_path).load()
    assert "births" not in state and births_count(state) == 500
    again, _ = lone_robot(clean, world_timeout=60)
    again.cfg.state_dir, again.cfg.resume = tmp_path, True
    again.slots, again.births_log = brain_slots(tmp_path), BirthsLog(tmp_path)
    again._resume()
    assert again.brains.births == births(500) and again.resumes == 1


def test_a_save_of_the_version_before_resumes_and_its_lineage_goes_into_the_log(clean: Scenario,
                                                                                tmp_path: Path) -> None:
    node, _ = lone_robot(clean, world_timeout=60)
    node.brains.births = births(3)
    node.last_tick = 40
    old = {**node.brains.state(), "node": np.array(json.dumps({"robot": "r00", "last_tick": 40, "counters": {},
                                                                "peers_answered": {}, "rejected": {}, "resumes": 0}))}
    brain_slots(tmp_path).save(old)  # births inside the state, no mark: as saved before the log
    again, _ = lone_robot(clean, world_timeout=60)
    again.cfg.state_dir, again.cfg.resume = tmp_path, True
    again.slots, again.births_log = brain_slots(tmp_path), BirthsLog(tmp_path)
    again._resume()
    assert again.brains.births == births(3)
    again.persist()
    state = brain_slots(tmp_path).load()
    assert BirthsLog(tmp_path).read(state, [])[0] == births(3)


def robot_in(clean: Scenario, folder: Path, resume: bool = False) -> RobotNode:
    from swarm.robot_files import checkpoint_slots

    node, _ = lone_robot(clean, world_timeout=60)
    node.cfg.state_dir, node.cfg.resume = folder, resume
    node.slots, node.checkpoint_slots = brain_slots(folder), checkpoint_slots(folder)
    node.births_log = BirthsLog(folder)
    return node


def test_a_robot_sent_back_to_a_checkpoint_chains_its_replay_from_there(clean: Scenario, tmp_path: Path) -> None:
    node = robot_in(clean, tmp_path)
    node.brains.births, node.last_tick = births(5), 99
    node.save_checkpoint(99)
    node.brains.births = births(5) + births(4, start=5, parent="r9.9")  # the future the world abandons
    node.persist()
    assert node.return_to_checkpoint(99) and node.brains.births == births(5)
    replayed = births(5) + births(2, start=5, parent="r7.7")
    node.brains.births = list(replayed)
    node.persist()
    again = robot_in(clean, tmp_path, resume=True)
    again.life = node.life
    again._resume()
    assert again.brains.births == replayed


def test_a_save_that_does_not_load_leaves_the_chain_as_it_was(clean: Scenario, tmp_path: Path) -> None:
    node = robot_in(clean, tmp_path)
    node.brains.births = births(3)
    early = {**node._brain_state(), "genome": np.zeros((1, 3))}  # an earlier save that does not fit the bank
    node.brains.births = births(6)
    node.persist()
    before = (node.births_log.chain.count, node.births_log.chain.head)
    with pytest.raises(ValueError):
        node._load_brain(early)
    assert (node.births_log.chain.count, node.births_log.chain.head) == before
    node.brains.births = births(8)
    node.persist()
    again = robot_in(clean, tmp_path, resume=True)
    again._resume()
    assert again.brains.births == births(8)


def test_a_log_deleted_after_a_return_is_written_again_with_its_own_offsets(tmp_path: Path) -> None:
    """The memory path must give this file's offsets, not the mark's: after the log is written again
    they differ when the old one held an abandoned future before the head."""
    log = BirthsLog(tmp_path)
    log.mark(births(3))
    early = log.mark(births(3))
    log.mark(births(3) + births(2, start=3, parent="r9.9"))  # abandoned
    found = log.read(saved(early), births(3) + births(2, start=3, parent="r9.9"))
    log.take_up(found[1])
    checkpoint = log.mark(births(5))
    (tmp_path / BIRTHS_LOG).unlink()  # only the log (a cleanup of *.log), the saves stay
    log.mark(births(6))
    back = log.read(saved(checkpoint), births(6))
    log.take_up(back[1])
    replayed = births(5) + births(2, start=5, parent="r7.7")
    new = log.mark(replayed)
    assert BirthsLog(tmp_path).read(saved(new), [])[0] == replayed


def test_a_log_deleted_before_a_resumed_robots_first_save_is_written_again_whole(tmp_path: Path) -> None:
    mark = BirthsLog(tmp_path).mark(births(4))
    resumed = BirthsLog(tmp_path)
    resumed.take_up(resumed.read(saved(mark), [])[1])
    (tmp_path / BIRTHS_LOG).unlink()
    new = resumed.mark(births(6))
    assert BirthsLog(tmp_path).read(saved(new), [])[0] == births(6)


@pytest.mark.parametrize("mark", ['{"count": Infinity, "head": "", "at": -1}', "[" * 100_000,
                                  '{"count": -2, "head": "", "at": -1}', '{"count": 2, "head": "x", "at": 0}', "7"])
def test_a_mark_that_is_not_one_is_a_state_error(tmp_path: Path, mark: str) -> None:
    with pytest.raises(StateError, match="lineage mark"):
        BirthsLog(tmp_path).read({LINEAGE_KEY: np.array(mark)}, [])


def test_a_line_with_a_lone_surrogate_is_a_state_error(tmp_path: Path) -> None:
    mark = BirthsLog(tmp_path).mark(births(1))
    parts = (tmp_path / BIRTHS_LOG).read_text().rstrip("\n").split("\t")
    (tmp_path / BIRTHS_LOG).write_text("\t".join([*parts[:7], '"\\ud800"', parts[8]]) + "\n")
    with pytest.raises(StateError, match="lacks birth 1"):
        BirthsLog(tmp_path).read(saved(mark), [])


def test_a_torn_line_longer_than_the_next_append_is_gone_after_it(tmp_path: Path) -> None:
    """The next line overwrites the torn one from its start; what of it lies beyond must not stay behind."""
    log = BirthsLog(tmp_path)
    mark = log.mark(births(4))
    log.close()
    whole = (tmp_path / BIRTHS_LOG).read_bytes()
    with open(tmp_path / BIRTHS_LOG, "ab") as fh:
        fh.write(b"4\t" + b"f" * 1000)  # a line torn by a crash, far longer than the next one
    resumed = BirthsLog(tmp_path)
    found = resumed.read(saved(mark), [])
    assert found is not None
    resumed.take_up(found[1])
    longer = resumed.mark(births(5))
    resumed.close()
    raw = (tmp_path / BIRTHS_LOG).read_bytes()
    assert raw.startswith(whole) and raw.count(b"\n") == 5 and raw.endswith(b"\n") and b"fff" not in raw
    assert BirthsLog(tmp_path).read(saved(longer), [])[0] == births(5)
