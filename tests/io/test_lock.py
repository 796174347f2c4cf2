"""rvdjax.io.lock, one owner per run folder: a second process is refused in one line naming
the holder; the lock of a process killed by SIGKILL is free and taken over (naming the dead
holder); re-entrant within a process; released on exit, leaving an empty record."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from rvdjax.io import lock

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _child(script):
    env = {**os.environ, "PYTHONPATH": REPO, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_second_process_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path):
    """One child tries the folder this test holds (refused, one line naming this pid), a
    second holds another folder and is killed by SIGKILL while holding it (its lock is free:
    taken over here, naming the dead pid). Both children start at once (JAX import ~1 s)."""
    held, dead = tmp_path / "held", tmp_path / "dead"
    contender = _child(
        f"""
        import sys
        from rvdjax.io import lock
        try:
            with lock.hold({str(held)!r}, "contender"):
                print("got it")
        except lock.LockError as e:
            print("refused:", e)
        """
    )
    holder = _child(
        f"""
        import sys
        from rvdjax.io import lock
        with lock.hold({str(dead)!r}, "the doomed holder"):
            print("holding", flush=True)
            sys.stdin.read()
        """
    )
    with lock.hold(held, "this test") as h:
        record = json.loads((held / lock.LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["command"] == "this test"
        assert h.stale is None
        with lock.hold(held) as again:  # re-entrant in this process
            assert again is h
        out, err = contender.communicate(timeout=120)
    assert err == "" and out.count("\n") == 1, (out, err)
    assert out.startswith(f"refused: {held} is in use by pid {os.getpid()} on ")
    assert "(this test), since " in out and "choose another --out" in out
    assert (held / lock.LOCK_NAME).read_bytes() == b""  # released: no record left
    assert holder.stdout.readline() == "holding\n", holder.stderr.read()
    with pytest.raises(lock.LockError, match=f"in use by pid {holder.pid} .*the doomed holder"):
        with lock.hold(dead):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=60)
    with lock.hold(dead, "the heir") as h:
        assert h.stale is not None and h.stale.startswith(f"pid {holder.pid} on ")
        assert "the doomed holder" in h.stale
    with lock.hold(dead) as h:  # released properly this time: nothing stale
        assert h.stale is None


def test_a_folder_that_cannot_hold_a_lock_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(lock.LockError, match="file/sub: cannot create the run folder: Not a dir"):
        with lock.hold(tmp_path / "file" / "sub"):
            pass


def test_without_flock_the_record_decides(tmp_path, monkeypatch):
    """A file system without locks (flock: ENOLCK): a record of a live process of this host
    refuses, one of a dead process is taken over."""
    import errno
    import fcntl
    import socket

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    out = tmp_path / "nolocks"
    out.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        for pid, refused in ((live.pid, True), (dead.pid, False)):
            rec = {"pid": pid, "host": socket.gethostname(), "command": "other", "since": 0}
            (out / lock.LOCK_NAME).write_text(json.dumps(rec))
            if refused:
                with pytest.raises(lock.LockError, match=f"in use by pid {pid} "):
                    with lock.hold(out):
                        pass
            else:
                with lock.hold(out) as h:
                    assert h.stale.startswith(f"pid {pid} ")
    finally:
        live.kill()
        live.wait()
