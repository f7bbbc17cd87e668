"""The real app (``python -m app``) under a real X server: plotted data, a screenshot that is not blank."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.paths import REPO_ROOT

pytestmark = [pytest.mark.xvfb, pytest.mark.slow]
ROOT = REPO_ROOT


def free_display() -> int:
    for n in range(91, 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise RuntimeError("no free X display number")


def png_pixels(path: Path) -> np.ndarray:
    from PySide6.QtGui import QImage

    image = QImage(str(path)).convertToFormat(QImage.Format.Format_RGB888)
    assert not image.isNull(), f"{path} is not an image"
    w, h, stride = image.width(), image.height(), image.bytesPerLine()
    data = np.frombuffer(bytes(image.constBits()), dtype=np.uint8).reshape(h, stride)
    return data[:, : 3 * w].reshape(h, w, 3)


def assert_not_blank(pixels: np.ndarray) -> None:
    colours = np.unique(pixels.reshape(-1, 3)[::7], axis=0)
    assert pixels.std() > 20.0, f"almost uniform image (std {pixels.std():.1f})"
    assert len(colours) > 50, f"only {len(colours)} colours"


@pytest.fixture
def xserver():
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (scripts/bootstrap.sh installs it)")
    n = free_display()
    proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1600x960x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 60  # bounds a broken test only
    while not Path(f"/tmp/.X11-unix/X{n}").exists():
        assert proc.poll() is None, "Xvfb exited"
        assert time.monotonic() < end, "Xvfb did not start"
        time.sleep(0.05)
    yield f":{n}"
    proc.terminate()
    proc.wait(5)


def test_real_app_plots_and_screenshot_is_not_blank(xserver, tmp_path):
    env = dict(os.environ)
    env.pop("QT_QPA_PLATFORM", None)  # a real xcb window, not offscreen
    env.update(DISPLAY=xserver, KARDAN_CONFIG_DIR=str(tmp_path / "config"),
               KARDAN_SCREENSHOT=str(tmp_path / "window.png"), KARDAN_QUIT_AFTER_S="18")
    app = subprocess.Popen([sys.executable, "-m", "app"], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        shot = tmp_path / "window.png"
        end = time.monotonic() + 150  # the app itself grabs what there is after SCREENSHOT_WAIT_S (120 s)
        while not shot.exists():  # written once 8 s of telemetry are on the plots
            if app.poll() is not None:
                pytest.fail(f"app exited early ({app.returncode}):\n{app.stdout.read()}")
            assert time.monotonic() < end, "no screenshot within 150 s"
            time.sleep(0.1)
        root = tmp_path / "root.png"
        root_shot_live = False
        if shutil.which("import"):
            subprocess.run(["import", "-display", xserver, "-window", "root", str(root)], check=True,
                           timeout=30)
            # the app quits KARDAN_QUIT_AFTER_S after its start, not after its screenshot: on a
            # loaded machine the window may be gone before the root grab, which then shows nothing
            root_shot_live = app.poll() is None
        out, _ = app.communicate(timeout=60)
    finally:
        if app.poll() is None:
            app.kill()
    assert app.returncode == 0, out
    assert "Traceback" not in out, out
    window = png_pixels(shot)
    assert window.shape[0] > 500 and window.shape[1] > 900
    assert_not_blank(window)
    # curves were drawn: pixels in the gyro pen's colour (#dd55dd) and the attitude pen's (#ff9933)
    # (signals off the zero line, where a grid line would blend with the pen)
    for rgb in ((0xDD, 0x55, 0xDD), (0xFF, 0x99, 0x33)):
        hits = np.all(np.abs(window.astype(int) - rgb) < 12, axis=2).sum()
        assert hits > 100, f"pen colour {rgb} drawn on only {hits} pixels"
    if root_shot_live:
        assert_not_blank(png_pixels(root))
    assert (tmp_path / "config" / "gui.toml").exists()  # settings were saved on quit
