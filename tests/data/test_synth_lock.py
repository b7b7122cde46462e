"""One writer per synthetic set: a second ``synth`` into a folder being written is refused, and the lock a killed
writer leaves behind is taken over by the next one, which finishes the set."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bev360.data.synthetic.writer import LOCK_FILE, SynthLockError, generate, write_lock
from bev360.data.verify import verify
from bev360.errors import UserError
from helpers.ci import REPO

#: A writer that holds the set's lock (the one ``generate`` takes) until it is killed.
HOLD_WRITE_LOCK = textwrap.dedent(
    """
    import sys, time
    from bev360.data.synthetic.writer import write_lock
    with write_lock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(300)
    """
)

ENV = {**os.environ, "PYTHONPATH": str(REPO / "src")}


def synth(root: Path, seed: int) -> subprocess.CompletedProcess[str]:
    """``python -m bev360.data synth`` of a 4-frame 16 × 32 set into ``root``."""
    return subprocess.run(
        [sys.executable, "-m", "bev360.data", "synth", "--out", str(root), "--frames", "4", "--height", "16"]
        + ["--seed", str(seed), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        env=ENV,
    )


def test_a_second_writer_is_refused_and_a_dead_writers_lock_is_taken_over(tmp_path: Path) -> None:
    root = tmp_path / "set"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_WRITE_LOCK, str(root)], stdout=subprocess.PIPE, text=True, env=ENV
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        second = synth(root, seed=1)
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in second.stderr, second.stderr
        assert (
            f"{root} is being written by another synth process (pid {holder.pid}, lock {root / LOCK_FILE})"
            in (lines[0])
        )
        assert sorted(p.name for p in root.iterdir()) == [LOCK_FILE]  # not one frame of its own
    finally:
        holder.send_signal(signal.SIGKILL)  # dies without cleaning up: its lock file stays, unlocked
        holder.wait()
    assert (root / LOCK_FILE).read_text().strip() == str(holder.pid)
    third = synth(root, seed=1)
    assert third.returncode == 0, third.stderr
    assert f"taking over the lock of synth process {holder.pid}, which is gone" in third.stderr
    assert not (root / LOCK_FILE).exists()
    report = verify(root)
    assert report.ok, report.format()


def test_the_lock_is_held_for_the_whole_write_and_is_no_part_of_the_set(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bev360.data.synthetic import writer

    root = tmp_path / "set"
    seen: list[bool] = []
    real_write_frame = writer._write_frame

    def write_frame_checking_the_lock(*args):
        # While a frame is written, another writer (here: a second lock in this process, another open file) fails.
        with pytest.raises(SynthLockError, match=r"being written by another synth process") as err:
            with write_lock(root):
                pass
        seen.append(isinstance(err.value, UserError))
        return real_write_frame(*args)

    monkeypatch.setattr(writer, "_write_frame", write_frame_checking_the_lock)
    generate(root, frames=2, image_size=(16, 32), progress=False)
    assert seen == [True, True]
    assert not (root / LOCK_FILE).exists()
    assert LOCK_FILE not in (root / "md5sums.txt").read_text()
