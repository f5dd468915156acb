import numpy as np
import pytest


@pytest.fixture(scope="session")
def body():
    from anthrotap.body import load_body_model

    return load_body_model()


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def sample_video():
    """The real two-person Sports2D demo clip, extracted by scripts/setup.sh."""
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "data" / "samples" / "sports2d_demo.mp4"
    assert path.is_file(), f"{path} missing: run scripts/setup.sh (it extracts the clip from the sports2d wheel)"
    return path
