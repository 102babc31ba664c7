"""Bad console input on the command line: one line, exit 2, before anything starts."""

import socket
import subprocess
import sys

import pytest

CLI = [sys.executable, "-m", "mdteleop.cli.main"]


def _run(*args, tmp_path, env=None):
    import os

    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=60, cwd=tmp_path,
                          env={**os.environ, **(env or {})})


@pytest.fixture
def key(tmp_path):
    from mdteleop.net.protocol import keygen

    return str(keygen(tmp_path / "k.key"))


def test_op_console_errors(tmp_path, key):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    cases = [
        (["--console", f"127.0.0.1:{port}"], "port in use"),
        (["--console", "10.1.2.3:0"], "not a loopback address"),
        (["--console", "a b:1"], "not a host name"),
        (["--device", "pointer"], "--device pointer needs --console"),
        (["--console", "--force-limit", "-1N"], "--force-limit"),
    ]
    for extra, msg in cases:
        r = _run("op", "--connect", "127.0.0.1:9", "--key", key, *extra, tmp_path=tmp_path)
        assert r.returncode == 2, (extra, r.stderr)
        assert r.stderr.count("\n") == 1 and msg in r.stderr, (extra, r.stderr)
    busy.close()


def test_top_camera_errors(tmp_path, key):
    for cam, msg in (("nosuch", "camera 'nosuch'"), ("opencv:0", "OpenCV"), ("pattern", "--camera-size")):
        extra = ["--camera-size", "huge"] if cam == "pattern" else []
        if cam == "opencv:0":
            pytest.importorskip("numpy")
            try:
                import cv2  # noqa: F401
                continue  # installed here: nothing missing to report
            except ImportError:
                pass
        r = _run("top", "--listen", "127.0.0.1:0", "--key", key, "--camera", cam, *extra, tmp_path=tmp_path)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and msg in r.stderr, (cam, r.stderr)


def test_console_command_errors(tmp_path):
    for args, msg in ((["--listen", "10.1.2.3:0"], "--remote"), (["--delay", "5s"], "delay_ms"),
                      (["--method", "xyz"], "method"), (["--camera", "opencv:0"], "offers sim, pattern"),
                      (["--world", "gazebo"], "--world 'gazebo'")):
        r = _run("console", *args, tmp_path=tmp_path)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and msg in r.stderr, (args, r.stderr)


def test_console_world_mujoco_without_mujoco_is_one_line(tmp_path):
    """Where MuJoCo is not importable (PYTHONPATH shadows it with a module that fails), --world mujoco
    is one line, exit 2."""
    fake = tmp_path / "shadow"
    fake.mkdir()
    (fake / "mujoco.py").write_text("raise ImportError('no mujoco here')\n")
    r = _run("console", "--world", "mujoco", tmp_path=tmp_path, env={"PYTHONPATH": str(fake)})
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--world mujoco" in r.stderr, r.stderr
