import os

import numpy as np
import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")


@pytest.fixture(scope="session")
def body():
    from anthrotap.body import load_body_model

    return load_body_model()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
