"""swarm.journal and the world checkpoint's use of it: a checkpoint holds the journal's length, not
the whole trace and rows, so its size does not grow with the run, and a resume cuts off records no
checkpoint counts."""

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from swarm.genome import GenomeLayout, Genomes
from swarm.journal import MARK_KEYS, WORLD_JOURNAL, Journal
from swarm.persist import StateError
from swarm.recorder import Recorder, RobotsView
from worldsim.scenario import Scenario
from worldsim.world import World

NO_ROBOTS = RobotsView(genome=np.zeros((0, GenomeLayout().size)), utility=np.zeros(0), energy=np.zeros(0),
                       tool=np.zeros(0, dtype=np.int64), deaths=0, embryo_updates=0)


def test_records_come_back_in_order_and_what_no_checkpoint_counts_is_cut_off(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.bin")
    journal.append(b"one")
    mark = journal.append(b"two")
    journal.append(b"three, for a checkpoint that was never written")
    journal.close()

    again = Journal(tmp_path / "j.bin")
    assert again.read(mark) == [b"one", b"two"]
    again.append(b"four")  # goes where "three" was
    assert Journal(tmp_path / "j.bin").read(again.length) == [b"one", b"two", b"four"]
    assert (tmp_path / "j.bin").stat().st_size == again.length


def test_a_short_or_damaged_journal_is_refused(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.bin")
    mark = journal.append(b"a record")
    journal.close()
    with pytest.raises(StateError, match="its checkpoint counts"):
        Journal(tmp_path / "j.bin").read(mark + 1)
    with pytest.raises(StateError, match="inside a record's header"):
        Journal(tmp_path / "j.bin").read(3)
    raw = bytearray((tmp_path / "j.bin").read_bytes())
    raw[-1] ^= 0xFF
    (tmp_path / "j.bin").write_bytes(bytes(raw))
    with pytest.raises(StateError, match="damaged record at byte 0"):
        Journal(tmp_path / "j.bin").read(mark)
    with pytest.raises(StateError, match="missing"):
        Journal(tmp_path / "none.bin").read(mark)


def record(rec: Recorder, world: World, ticks: int) -> None:
    for _ in range(ticks):
        i = world.tick
        world.step(np.zeros(world.n), np.ones(world.n, dtype=np.int64))
        rec.record_tick(i)
        if rec.wants_interval(i):
            rec.record_interval(i, NO_ROBOTS)


def same_rows(a: list[dict], b: list[dict]) -> bool:
    """Equal, NaN for NaN (a row of a run with no robot reporting is mostly NaN)."""
    return json.dumps(a) == json.dumps(b)


def state_bytes(state: dict[str, np.ndarray]) -> int:
    return sum(np.asarray(v).nbytes for v in state.values())


def test_a_checkpoint_does_not_grow_with_the_run_and_restores_the_same_trace_and_rows(clean: Scenario,
                                                                                     tmp_path: Path) -> None:
    scenario, genomes = clean.with_overrides(robots=2), Genomes(GenomeLayout())
    world = World(scenario, 1)
    rec = Recorder(tmp_path, world, 5000, 10, {}, genomes)
    rec.begin(NO_ROBOTS)
    record(rec, world, 200)
    early = state_bytes(rec.checkpoint_state())
    record(rec, world, 2000)
    state = rec.checkpoint_state()
    assert state_bytes(state) == early  # the old checkpoint held 2200 ticks of trace and 220 rows more

    again = World(scenario, 1)
    again.load_state(world.state())
    restored = Recorder(tmp_path, again, 5000, 10, {}, genomes)
    restored.restore(state)
    assert np.array_equal(restored.trace, rec.trace) and same_rows(restored.rows, rec.rows) and len(rec.rows) == 220

    # carry on from there: the next checkpoint appends only what is new, and reads back whole
    record(restored, again, 100)
    later = restored.checkpoint_state()
    third = Recorder(tmp_path, World(scenario, 1), 5000, 10, {}, genomes)
    third.restore(later)
    assert np.array_equal(third.trace[:2300], restored.trace[:2300]) and same_rows(third.rows, restored.rows)


def test_a_resume_after_a_checkpoint_that_was_never_written_takes_the_one_before(clean: Scenario,
                                                                                tmp_path: Path) -> None:
    """Journal appended, then the world died before its checkpoint file was replaced: the resumed world
    carries on from the checkpoint on disk, and its next append goes over the orphaned record."""
    scenario, genomes = clean.with_overrides(robots=2), Genomes(GenomeLayout())
    world = World(scenario, 1)
    rec = Recorder(tmp_path, world, 1000, 10, {}, genomes)
    record(rec, world, 300)
    on_disk = rec.checkpoint_state()
    record(rec, world, 300)
    rec.checkpoint_state()  # its checkpoint file never written
    mark = int(on_disk[MARK_KEYS[0]])
    assert (tmp_path / WORLD_JOURNAL).stat().st_size > mark

    again = World(scenario, 1)
    again.load_state(world_at(scenario, 300))
    restored = Recorder(tmp_path, again, 1000, 10, {}, genomes)
    restored.restore(on_disk)
    assert np.array_equal(restored.trace[:300], rec.trace[:300]) and not restored.trace[300:].any()
    assert len(restored.rows) == 30
    record(restored, again, 100)
    later = restored.checkpoint_state()
    assert (tmp_path / WORLD_JOURNAL).stat().st_size == int(later[MARK_KEYS[0]])  # the orphan is gone
    third = Recorder(tmp_path, World(scenario, 1), 1000, 10, {}, genomes)
    third.restore(later)
    assert np.array_equal(third.trace[:400], rec.trace[:400]) and len(third.rows) == 40  # a world is deterministic


def world_at(scenario: Scenario, ticks: int) -> dict[str, np.ndarray]:
    world = World(scenario, 1)
    for _ in range(ticks):
        world.step(np.zeros(world.n), np.ones(world.n, dtype=np.int64))
    return world.state()


def test_a_checkpoint_of_the_version_before_the_journal_resumes_and_so_do_the_ones_after(clean: Scenario,
                                                                                       tmp_path: Path) -> None:
    """The first checkpoint after such a resume journals the whole run so far, not only what came since."""
    scenario, genomes = clean.with_overrides(robots=2), Genomes(GenomeLayout())
    world = World(scenario, 1)
    memory_only = Recorder(None, world, 1000, 10, {}, genomes)  # writes the old, whole form
    record(memory_only, world, 250)
    state = memory_only.checkpoint_state()
    assert "rec.trace" in state and MARK_KEYS[0] not in state
    again = World(scenario, 1)
    again.load_state(world.state())
    restored = Recorder(tmp_path, again, 1000, 10, {}, genomes)
    restored.restore(state)
    assert np.array_equal(restored.trace, memory_only.trace) and same_rows(restored.rows, memory_only.rows)

    record(restored, again, 100)
    record(memory_only, world, 100)
    third = Recorder(tmp_path, World(scenario, 1), 1000, 10, {}, genomes)
    third.restore(restored.checkpoint_state())
    assert np.array_equal(third.trace, memory_only.trace) and same_rows(third.rows, memory_only.rows)


def checkpointed_folder(clean: Scenario, folder: Path, run: str) -> None:
    from swarm.persist import save_npz_atomic
    from swarm.world_files import CHECKPOINT

    world = World(clean.with_overrides(robots=2), 1)
    rec = Recorder(folder, world, 1000, 10, {}, Genomes(GenomeLayout()))
    record(rec, world, 100)
    save_npz_atomic(folder / CHECKPOINT, {**rec.checkpoint_state(), "node.meta": np.array(json.dumps({"run": run}))})


@pytest.mark.parametrize("damage, said", [
    (lambda raw: raw[:-1], r"world_journal.bin holds \d+ bytes, its checkpoint counts \d+"),
    (lambda raw: raw[:-1] + bytes([raw[-1] ^ 0xFF]), r"world_journal.bin has a damaged record at byte 0"),
    (lambda raw: None, r"world_journal.bin is missing \(its checkpoint counts \d+ bytes of it\)"),
])
def test_resume_refuses_a_checkpoint_whose_journal_is_short_damaged_or_gone_before_it_starts(
        clean: Scenario, tmp_path: Path, damage: Callable[[bytes], bytes | None], said: str) -> None:
    """Said by check_checkpoint, which swarm run --resume and swarm world --resume call before anything
    starts or any result is cleared; in one line naming the journal."""
    from swarm.world_files import Unresumable, check_checkpoint

    checkpointed_folder(clean, tmp_path, "run-a")
    check_checkpoint(tmp_path, "run-a")  # whole: nothing to say
    journal = tmp_path / WORLD_JOURNAL
    damaged = damage(journal.read_bytes())
    journal.unlink()
    if damaged is not None:
        journal.write_bytes(damaged)
    with pytest.raises(Unresumable, match=rf"^cannot resume: {tmp_path}/{said}; start the run over") as caught:
        check_checkpoint(tmp_path, "run-a")
    assert "\n" not in str(caught.value)
    check_checkpoint(tmp_path, "run-b")  # another run's checkpoint is not resumed: not in that run's way


def test_a_world_that_starts_over_drops_the_checkpoint_before_its_journal(clean: Scenario, tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Without --resume, or over another run's checkpoint, or with a journal and no checkpoint: a crash at
    the new run's first checkpoint must not leave the old checkpoint counting journal records that are gone."""
    import swarm.world_files
    from swarm.transport import MemoryBus, MemoryTransport
    from swarm.world_files import CHECKPOINT
    from swarm.world_service import WorldConfig, WorldNode

    synced_with_journal = []  # at each folder sync: was the journal still there (it must go last)?
    monkeypatch.setattr(swarm.world_files, "fsync_folder",
                        lambda folder: synced_with_journal.append((folder / WORLD_JOURNAL).exists()))
    for resume, checkpoint in ((False, True), (True, True), (True, False)):
        checkpointed_folder(clean, tmp_path, "run-a")
        if not checkpoint:
            (tmp_path / CHECKPOINT).unlink()
        synced_with_journal.clear()
        cfg = WorldConfig(steps=1000, out=tmp_path, resume=resume, run_id="run-b")
        node = WorldNode(MemoryTransport(MemoryBus()), World(clean.with_overrides(robots=2), 1), cfg,
                         Genomes(GenomeLayout()))
        node.recorder = Recorder(tmp_path, node.world, 1000, 10, {}, Genomes(GenomeLayout()))
        assert (node._resume() if resume else node._start_over()) == 0
        assert not (tmp_path / CHECKPOINT).exists() and not (tmp_path / WORLD_JOURNAL).exists()
        assert synced_with_journal == ([True] if checkpoint else [])


def test_a_world_run_without_resume_drops_a_stale_checkpoint_and_journal(clean: Scenario, tmp_path: Path) -> None:
    """The world's run itself: 60 ticks write no checkpoint of their own (one a second at most), so
    whatever checkpoint is left afterwards would be the stale one."""
    import asyncio

    from memnodes import run_on_bus

    from swarm.params import BrainParams
    from swarm.world_files import CHECKPOINT

    (tmp_path / "world").mkdir()
    checkpointed_folder(clean, tmp_path / "world", "run-a")
    summary, _, _ = asyncio.run(run_on_bus(clean.with_overrides(robots=2), BrainParams(), 3, 60, tmp_path))
    assert summary["steps_run"] == 60 and summary["world_checkpoints"] == 0
    assert not (tmp_path / "world" / CHECKPOINT).exists() and not (tmp_path / "world" / WORLD_JOURNAL).exists()


def test_a_finished_run_whose_journal_was_deleted_is_not_called_unresumable(clean: Scenario, tmp_path: Path) -> None:
    """The journal grows by megabytes a day: deleting it once a run is over must not turn the finished
    run's `--resume` (a reboot under systemd) into advice to start over, which would clear its results."""
    from swarm.world_files import DONE, Unresumable, check_checkpoint

    checkpointed_folder(clean, tmp_path, "run-a")
    (tmp_path / WORLD_JOURNAL).unlink()
    with pytest.raises(Unresumable):
        check_checkpoint(tmp_path, "run-a")
    (tmp_path / DONE).write_text(json.dumps({"run": "run-a", "final_tick": 1000}))
    check_checkpoint(tmp_path, "run-a")  # finished: the world says so and stops
    (tmp_path / DONE).write_text(json.dumps({"run": "run-b", "final_tick": 1000}))
    with pytest.raises(Unresumable):
        check_checkpoint(tmp_path, "run-a")


def test_a_record_that_does_not_decode_is_named_in_words(tmp_path: Path) -> None:
    from swarm.journal import read_world_records

    journal = Journal(tmp_path / WORLD_JOURNAL)
    length = journal.append(b"\xc1" * 100)  # a valid checksum over a body that is not msgpack
    mark = dict(zip(MARK_KEYS, (np.array(length), np.array(0), np.array(0)), strict=True))
    with pytest.raises(StateError, match=r"has a record that does not decode \(record 1: \w+"):
        read_world_records(Journal(tmp_path / WORLD_JOURNAL), mark)


@pytest.mark.parametrize("ticks, rows", [(3, 3), (3, 1), (4, 2), (2, 2)])
def test_a_journal_holding_other_counts_of_ticks_or_rows_than_its_mark_is_damaged(tmp_path: Path, ticks: int,
                                                                                 rows: int) -> None:
    from swarm.journal import JournalDamaged, append_world_record, read_world_records

    journal = Journal(tmp_path / WORLD_JOURNAL)
    length = append_world_record(journal, np.arange(3.0), [{"tick": 1}, {"tick": 2}], None)
    journal.close()

    def mark(t: int, r: int) -> dict[str, np.ndarray]:
        return dict(zip(MARK_KEYS, (np.array(length), np.array(t), np.array(r)), strict=True))

    trace, got = read_world_records(Journal(tmp_path / WORLD_JOURNAL), mark(3, 2))
    assert trace.tolist() == [0.0, 1.0, 2.0] and got == [{"tick": 1}, {"tick": 2}]
    with pytest.raises(JournalDamaged, match=f"holds 3 ticks and 2 rows, its checkpoint counts {ticks} and {rows}"):
        read_world_records(Journal(tmp_path / WORLD_JOURNAL), mark(ticks, rows))
