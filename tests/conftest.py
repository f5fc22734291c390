import os
from pathlib import Path

import pytest

from rigctl.params import CONFIG_DIR, Scenario, load_scenario

SCENARIOS = CONFIG_DIR / "scenarios"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario(SCENARIOS / "paper.toml")


@pytest.fixture(scope="session")
def rig(paper):
    return paper.model


@pytest.fixture
def tmp_configs(tmp_path: Path) -> Path:
    """A writable copy of configs/ for tests that break a file on purpose."""
    import shutil

    dst = tmp_path / "configs"
    shutil.copytree(CONFIG_DIR, dst)
    return dst


@pytest.fixture(autouse=True)
def _no_real_time_left_behind():
    """No test leaves a thread of the test run at a real-time policy: such a thread (or a
    main thread a command switched to SCHED_FIFO in-process) starves the threads of every
    later test, whose timing then fails far from the cause."""
    yield
    left = []
    for tid in os.listdir("/proc/self/task"):
        try:
            policy = os.sched_getscheduler(int(tid))
        except OSError:  # the thread ended meanwhile
            continue
        if policy not in (os.SCHED_OTHER, os.SCHED_BATCH, os.SCHED_IDLE):
            left.append(int(tid))
    assert not left, f"threads {left} left at a real-time scheduling policy"
