import sys
from pathlib import Path

import numpy as np
import pytest

from worldsim.scenario import Scenario, load_scenario

sys.path.insert(0, str(Path(__file__).parent))  # tests/procs.py


@pytest.fixture
def clean() -> Scenario:
    return load_scenario("clean")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
