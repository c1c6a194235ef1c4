"""`lmid up --fresh`: it empties a state dir of `lmid up`, and nothing that another process still uses.

Locks are `flock`s, held per open file, so a lock taken here in the test stands for a process (an
event generator, an estimator) that still runs on the state dir."""

import pytest

from agents.deployment.up import UpConfig, lock_state_dir
from protocol.durable import DirectoryLock
from protocol.errors import InputError


def previous_run(state):
    """What an earlier `lmid up` leaves: its lock, event logs with their locks, a checkpoint, logs."""
    (state / "events").mkdir(parents=True, exist_ok=True)
    (state / "logs").mkdir(exist_ok=True)
    (state / "up.lock").write_text("123")
    for name, text in (("events/r1.events", "log"), ("events/r1.events.lock", ""), ("estimator.lock", ""),
                       ("estimator-pioneer-2at.ckpt", "ckpt"), ("logs/router.log", "")):  # fmt: skip
        (state / name).write_text(text)


def test_fresh_empties_a_state_dir_that_nothing_uses(tmp_path):
    previous_run(tmp_path / "s")
    lock = lock_state_dir(UpConfig(state_dir=tmp_path / "s", fresh=True))
    lock.close()
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["logs", "up.lock"]


@pytest.mark.parametrize("held", ["events/r1.events.lock", "estimator.lock"])
def test_fresh_refuses_while_a_process_holds_a_lock_in_it_and_deletes_nothing(tmp_path, held):
    state = tmp_path / "s"
    previous_run(state)
    running = DirectoryLock(state / held, "a process still running")
    try:
        with pytest.raises(InputError, match=r"--fresh: .* in use by pid .*; stop it first"):
            lock_state_dir(UpConfig(state_dir=state, fresh=True))
        assert (state / "events" / "r1.events").read_text() == "log"
        assert (state / "estimator-pioneer-2at.ckpt").read_text() == "ckpt"
        lock_state_dir(UpConfig(state_dir=state)).close()  # the refusal left the dir usable: up.lock was freed
    finally:
        running.close()


def test_fresh_refuses_a_directory_that_holds_what_up_does_not_make(tmp_path):
    """A user's folder given by mistake, also one a plain `lmid up` once ran on (its up.lock is there)."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    for _ in range(2):  # the refusal leaves nothing behind
        with pytest.raises(InputError, match=r"empties only what lmid up made.* thesis\.tex: empty it yourself"):
            lock_state_dir(UpConfig(state_dir=mine, fresh=True))
    assert [p.name for p in mine.iterdir()] == ["thesis.tex"]
    lock_state_dir(UpConfig(state_dir=mine)).close()  # a plain up runs there: it is the user's choice
    previous_run(mine)
    with pytest.raises(InputError, match=r"thesis\.tex"):
        lock_state_dir(UpConfig(state_dir=mine, fresh=True))
    assert (mine / "thesis.tex").read_text() == "years of work" and (mine / "events" / "r1.events").exists()
    lock_state_dir(UpConfig(state_dir=tmp_path / "new", fresh=True)).close()  # a new (empty) dir is fine


def test_fresh_never_writes_through_a_lock_that_is_a_link(tmp_path):
    state = tmp_path / "s"
    previous_run(state)
    (tmp_path / "user.lock").write_text("IMPORTANT DATA")
    (state / "events" / "evil.lock").symlink_to(tmp_path / "user.lock")
    (state / "events" / "dangling.lock").symlink_to(tmp_path / "made.lock")
    lock_state_dir(UpConfig(state_dir=state, fresh=True)).close()
    assert (tmp_path / "user.lock").read_text() == "IMPORTANT DATA" and not (tmp_path / "made.lock").exists()
    assert sorted(p.name for p in state.iterdir()) == ["logs", "up.lock"]
