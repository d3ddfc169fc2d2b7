"""Storage and power (issue 22): the learned state's save killed at 200+ random instants, a save on a full or
read-only directory, and a restart after a crash.

The kill test runs the very writer the daemon's save uses (``gateway.statefile.write_atomic`` for each wheel's
file, then ``fsync_dir``: what ``LearningStore.save`` does) in a child process that imports nothing else, with
the real state documents of an engine; the child marks the phase it is in (test instrumentation: its
``os.write`` goes in 512-byte pieces with a pause, and each fsync and rename is preceded by a pause, so that
the kills land inside each of them). After each SIGKILL the next start (``LearningStore.load`` on an engine)
must find every file whole, the old save or the new one, and say which generation it loaded."""
import json
import logging
import mmap
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.learning_state import LearningStore
from gateway.statefile import read_json

KILLS = 220
PHASES = ("start", "open", "write", "fsync", "rename", "between files", "dir fsync")

CHILD = r'''
import mmap, os, struct, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from gateway import statefile
directory, start = Path(sys.argv[2]), int(sys.argv[3])
templates = {p.name: p.read_text() for p in sorted(Path(sys.argv[4]).glob("learning-*.json"))}
f = open(sys.argv[5], "r+b"); mm = mmap.mmap(f.fileno(), 16)
def phase(k, g):
    mm[0:16] = struct.pack("<qq", k, g)
real_write, real_fsync, real_replace, real_open = os.write, os.fsync, os.replace, os.open
G = [start]
def slow_write(fd, data):
    phase(2, G[0]); time.sleep(0.0002)
    return real_write(fd, bytes(data[:512]))
def slow_fsync(fd):
    phase(3, G[0]); time.sleep(0.0005); real_fsync(fd)
def slow_replace(a, b):
    phase(4, G[0]); time.sleep(0.0005); real_replace(a, b); phase(5, G[0])
def slow_open(path, *a, **k):
    if str(path).endswith(".tmp"):
        phase(1, G[0])
    return real_open(path, *a, **k)
os.write, os.fsync, os.replace, os.open = slow_write, slow_fsync, slow_replace, slow_open
print("ready", flush=True)
while True:
    g = G[0]
    for name, text in templates.items():
        statefile.write_atomic(directory / name, text.replace('"generation": 1,', f'"generation": {g},', 1))
        phase(5, g); time.sleep(0.0003)
    phase(6, g)
    statefile.fsync_dir(directory)
    G[0] = g + 1
'''


@pytest.fixture(scope="module")
def engine_docs(tmp_path_factory):
    """A (warm) engine, and its four wheels' state documents of generation 1 as the daemon saves them."""
    core = GatewayCore(GatewayConfig())
    tpl = tmp_path_factory.mktemp("templates")
    store = LearningStore(core, tpl)
    assert store.save() and store.generation == 1
    for p in tpl.glob("learning-*.json"):
        assert '"generation": 1,' in p.read_text()
    return core, tpl


def generation_of(text: str) -> int:
    return json.loads(text)["generation"]


def test_sigkill_at_random_instants_of_the_save_leaves_the_old_or_the_new_file_whole(tmp_path, engine_docs, caplog):
    core, tpl = engine_docs
    templates = {p.name: p.read_text() for p in tpl.glob("learning-*.json")}

    def expected(name, g):
        return templates[name].replace('"generation": 1,', f'"generation": {g},', 1)

    state = tmp_path / "state"
    state.mkdir()
    for name in templates:                      # the state before the first save: generation 1
        (state / name).write_text(expected(name, 1))
    mark = tmp_path / "phase"
    mark.write_bytes(b"\0" * 16)
    rng = random.Random(22)
    hits = {p: 0 for p in PHASES}
    prev = {name: 1 for name in templates}
    start = 2
    root = str(Path(__file__).resolve().parent.parent)
    caplog.set_level(logging.INFO, logger="gateway")
    for k in range(KILLS):
        mark.write_bytes(b"\0" * 16)
        child = subprocess.Popen([sys.executable, "-c", CHILD, root, str(state), str(start), str(tpl), str(mark)],
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.0, 0.06))      # a four-file save takes ~25 ms here: kills land in every phase
        child.send_signal(signal.SIGKILL)
        child.wait()
        child.stdout.close()
        with open(mark, "rb") as f:
            mm = mmap.mmap(f.fileno(), 16, access=mmap.ACCESS_READ)
            ph, g_dead = int.from_bytes(mm[0:8], "little"), int.from_bytes(mm[8:16], "little")
            mm.close()
        hits[PHASES[ph]] += 1
        # every file is whole and is the old save or the new one (or the save before that, completed)
        for name in templates:
            text = (state / name).read_text()
            g = generation_of(text)
            assert text == expected(name, g), (k, name, "not a whole save")
            assert g == prev[name] or (max(prev[name], start) <= g <= max(g_dead, start)), (k, name, g, prev[name])
            prev[name] = g
        # the next start: loads every wheel and says which generation, and clears an unfinished temporary
        caplog.clear()
        store = LearningStore(core, state)
        loaded = store.load()
        assert sorted(loaded) == ["FL", "FR", "RL", "RR"]
        said = {r.getMessage().split()[0]: r.getMessage() for r in caplog.records if "learned state loaded" in r.getMessage()}
        for pos in loaded:
            assert f"generation {prev[f'learning-{pos}.json']}," in said[pos], said[pos]
        assert not list(state.glob(".*.tmp"))
        start = max(prev.values()) + 1
    assert sum(hits.values()) == KILLS >= 200
    for p in ("write", "fsync", "rename", "between files"):   # inside the write, and between the renames
        assert hits[p] >= 5, hits
    print("kills by phase:", hits)


def test_a_save_on_a_full_or_read_only_directory_is_logged_retried_and_never_half_written(tmp_path, engine_docs,
                                                                                             caplog):
    """A tmpfs too small for the state (ENOSPC inside the write) and a read-only remount of it: the save fails,
    is logged once, the old files stay whole; once there is room and it is writable, the retry goes through."""
    core, tpl = engine_docs
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    size = sum(p.stat().st_size for p in tpl.glob("learning-*.json"))
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={2 * size + 65536}", "tmpfs", str(mnt)]).returncode:
        pytest.skip("cannot mount a tmpfs here (not root?)")
    try:
        caplog.set_level(logging.INFO, logger="gateway")
        store = LearningStore(core, mnt)
        assert store.save()                                  # generation 1 fits
        old = {p.name: p.read_bytes() for p in mnt.glob("learning-*.json")}
        filler = mnt / "filler"
        try:
            with open(filler, "wb") as f:                    # fill the disk
                while True:
                    f.write(b"\0" * 4096)
                    f.flush()
        except OSError:
            pass
        assert not store.save()                              # ENOSPC: no crash
        assert not store.save()
        assert {p.name: p.read_bytes() for p in mnt.glob("learning-*.json")} == old     # old files whole
        assert not list(mnt.glob(".*.tmp"))
        failed = [r for r in caplog.records if "not saved" in r.getMessage()]
        assert len(failed) == 1 and "No space left" in failed[0].getMessage()     # logged once per episode
        # retried by the daemon's timer every SAVE_RETRY_S, not SAVE_PERIOD_S
        store._last_save = 0.0
        assert not store.maybe_save(4.0) and store.maybe_save(5.1)
        filler.unlink(missing_ok=True)
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        caplog.clear()
        assert not store.save()                              # read-only
        assert {p.name: p.read_bytes() for p in mnt.glob("learning-*.json")} == old
        subprocess.run(["mount", "-o", "remount,rw", str(mnt)], check=True)
        assert store.save()                                  # the retry goes through, and says so
        assert any("saved again" in r.getMessage() for r in caplog.records)
        for p in mnt.glob("learning-*.json"):
            assert read_json(p)["generation"] == store.generation >= 2
    finally:
        subprocess.run(["umount", "-l", str(mnt)])
