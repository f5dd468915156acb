import numpy as np
import pytest


#: Mesh recovery settings of the orchestration, cache and fault tests, which check how stages run,
#: resume and are keyed, not label accuracy: the small tiles and the silhouette term (which
#: double the stage's time) are off there. The defaults run in test_annotate_real (CLI), the
#: detection, fitting, re-linking and orientation tests, and the benchmarks.
ORCHESTRATION_MESH = {"detection": {"tile_levels": 1}, "silhouette": {"enabled": False}}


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


@pytest.fixture(scope="session")
def server():
    """A real Prefect server (Prefect's test harness, SQLite) for the flow tests; yields its API URL."""
    import os

    os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    os.environ["DO_NOT_TRACK"] = "1"
    from prefect.settings import get_current_settings
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield get_current_settings().api.url


#: Frames of the real clip the flow tests run on: two people in view, ~200 exported tracks and
#: ~7,600 labelled points at 320 px, and long enough (100 >= 95 frames) to be trainable.
CLIP_FRAMES = (60, 160)


@pytest.fixture(scope="session")
def clip(sample_video, tmp_path_factory):
    """100 frames of the real clip at 320 px as a small file (the flow and fault tests)."""
    from anthrotap.export import write_video
    from anthrotap.video import DecodeConfig, read_frames

    frames, fps = read_frames(sample_video, DecodeConfig(max_frames=CLIP_FRAMES[1], max_side=320))
    return write_video(tmp_path_factory.mktemp("clip") / "clip.mp4", frames[CLIP_FRAMES[0]:], fps)


@pytest.fixture(scope="session")
def short_clip(sample_video, tmp_path_factory):
    """The first 24 frames of the real clip at 320 px: too short for the training loader."""
    from anthrotap.export import write_video
    from anthrotap.video import DecodeConfig, read_frames

    frames, fps = read_frames(sample_video, DecodeConfig(max_frames=24, max_side=320))
    return write_video(tmp_path_factory.mktemp("short") / "short.mp4", frames, fps)


from storage.testing import S3_ENV, start_s3_server, stop_process  # noqa: E402  (tests import them from here)


@pytest.fixture(scope="session")
def s3_server():
    """A real S3-compatible server (moto) on loopback for the object-store tests; yields its URL and
    points this process's S3 clients (and the processes it starts) at it through the environment."""
    import os

    proc, url = start_s3_server()
    saved = {k: os.environ.get(k) for k in (*S3_ENV, "AWS_ENDPOINT_URL")}
    os.environ.update(S3_ENV, AWS_ENDPOINT_URL=url)
    try:
        yield url
    finally:
        stop_process(proc)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3_server, tmp_path, monkeypatch):
    """A fresh bucket on the loopback S3 server, as ``s3://<name>``; this test's own scratch folder."""
    import uuid

    import fsspec

    name = f"t{uuid.uuid4().hex[:12]}"
    fs, _ = fsspec.url_to_fs(f"s3://{name}")
    fs.mkdir(name)
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "scratch"))
    return f"s3://{name}"
