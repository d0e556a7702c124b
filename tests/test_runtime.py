"""The process-wide settings: freed memory reused (no page faults), long-lived objects frozen."""

import platform
import subprocess
import sys

import pytest

# Minor page faults per eager step of highway-hard at B = 256 (after a warm-up), printed.
_FAULTS = """
import resource, sys, torch
from safecav.runtime import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() and keep_freed_memory()  # a second call is a no-op
import safecav
torch.set_num_threads(1)
env = safecav.make("highway-hard", num_envs=256, seed=0, invalid_action="substitute")
env.reset()
actions = torch.zeros(256, env.num_agents, dtype=torch.long)
for _ in range(5):
    env.step(actions)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    env.step(actions)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
"""


def _faults_per_step(mode: str) -> float:
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True
    )
    return float(out.stdout.split()[-1])


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="needs glibc"
)
def test_kept_memory_is_reused_without_page_faults():
    default, kept = _faults_per_step("default"), _faults_per_step("keep")
    assert kept < 50, (default, kept)
    assert default > 5 * kept, (default, kept)  # glibc's default returns and re-faults pages


@pytest.mark.parametrize(
    "cores, load, threads", [(2, 0.1, 2), (2, 1.2, 1), (2, 6.0, 1), (8, 3.0, 5), (8, 0.0, 8)]
)
def test_default_threads_leave_the_cores_other_processes_use(monkeypatch, cores, load, threads):
    from safecav import runtime

    monkeypatch.setattr(runtime, "available_cores", lambda: cores)
    monkeypatch.setattr(runtime.os, "getloadavg", lambda: (load, load, load))
    assert runtime.default_threads() == threads


# Objects a full collection scans after the env is built and stepped, and whether a reference
# cycle made afterwards is still freed, printed.
_SCANNED = """
import gc, sys, weakref, torch
import safecav
from safecav.runtime import freeze_again, freeze_long_lived_objects
env = safecav.make("intersection", num_envs=8, seed=0, shield="mask")
obs, info = env.reset()
env.step(torch.full((8, env.num_agents), env.emergency_stop))
if sys.argv[1] == "freeze":
    freeze_long_lived_objects()
freeze_again()  # freezes only in a process that froze before
scanned = sum(len(gc.get_objects(generation=g)) for g in range(3))
class Node:
    pass
a, b = Node(), Node()
a.other, b.other = b, a
freed = []
ref = weakref.ref(a, lambda _: freed.append(True))
del a, b
gc.collect()
print(scanned, gc.get_freeze_count(), int(bool(freed)))
"""


def _scanned(mode: str) -> list[int]:
    out = subprocess.run(
        [sys.executable, "-c", _SCANNED, mode], capture_output=True, text=True, check=True
    )
    return [int(x) for x in out.stdout.split()[-3:]]


def test_frozen_objects_leave_the_collector_and_new_garbage_is_still_freed():
    scanned, frozen, freed = _scanned("freeze")
    before, never_frozen, freed_before = _scanned("none")
    assert before > 50_000  # torch's imports: what every full collection scans unfrozen
    assert never_frozen == 0  # freeze_again leaves a process that never froze alone
    assert frozen > before // 2 and scanned < before // 100
    assert freed == 1 and freed_before == 1  # a cycle made later is collected either way
