"""Security: no network at run time, no unguarded unpickling, loopback-only servers, output names
that stay under the output root."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CODE = [p for d in ("anthrotap", "storage", "tasks", "flows") for p in (ROOT / d).rglob("*.py")]


@pytest.mark.slow
def test_annotating_works_with_the_network_blocked(clip, tmp_path):
    """The whole in-process pipeline (Anny, BlazePose, flow, ray casting, export) in a network
    namespace with only loopback: nothing is downloaded at run time."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-n", "true"]).returncode != 0:
        pytest.skip("cannot create a network namespace here (unshare -n)")
    script = (
        "import socket, sys\n"
        "s = socket.socket(); s.settimeout(2)\n"
        "assert s.connect_ex(('1.1.1.1', 443)) != 0, 'network reachable: the test would prove nothing'\n"
        "from anthrotap.annotate import annotate_video\n"
        f"summary = annotate_video({str(clip)!r}, {str(tmp_path / 'out')!r})\n"
        "print('TRACKS', summary['tracks_kept'])\n"
    )
    done = subprocess.run(["unshare", "-n", sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert int(done.stdout.split("TRACKS")[1]) > 0
    assert (tmp_path / "out" / "labels" / "clip.npy").is_file()


def test_no_unguarded_pickle_or_torch_load():
    """pickle.load only behind the explicit trust flag; torch.load only with weights_only=True."""
    for path in CODE:
        text = path.read_text()
        for m in re.finditer(r"torch\.load\(([^)]*)\)", text):
            assert "weights_only=True" in m.group(1), f"{path}: {m.group(0)}"
        for m in re.finditer(r"pickle\.loads?\(", text):
            before = text[:m.start()]
            func = before[before.rfind("\ndef "):]
            assert "trust" in func, f"{path}: pickle.load outside a trust-flag guarded function"
        assert "allow_pickle=True" not in text or path.name == "export.py", path  # only the training export writes
    from anthrotap.mesh.hmr_import import read_pickle

    with pytest.raises(Exception, match="trust"):
        read_pickle(ROOT / "pyproject.toml")


def test_servers_bind_to_loopback():
    assert 'host = "127.0.0.1"' in (ROOT / "prefect.toml").read_text()
    for script in (ROOT / "scripts").glob("*.sh"):
        text = script.read_text()
        assert "0.0.0.0" not in text, script
        if "prefect server start" in text:
            assert "--host 127.0.0.1" in text or "127.0.0.1" in text, script
    assert "0.0.0.0" not in "".join(p.read_text() for p in CODE)


@pytest.mark.parametrize("name", ["../../etc/passwd", "/abs/path", "a/../../b", "..", "~/x", "c:\\win\\x"])
def test_output_names_stay_under_the_output_root(tmp_path, name):
    from anthrotap.export import safe_name

    try:
        stem = safe_name(name)
    except Exception:
        return  # refusing is fine
    target = (tmp_path / "labels" / f"{stem}.npy").resolve()
    assert target.parent == (tmp_path / "labels").resolve()
