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
