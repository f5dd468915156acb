import numpy as np
import pytest


@pytest.fixture(scope="session")
def body():
    from anthrotap.body import load_body_model

    return load_body_model()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
