"""Start the ground station window (``kardan`` / ``kardan gui``).

Environment (for scripted screenshots and smoke tests):

* ``KARDAN_SCREENSHOT=path.png`` grab the window into ``path.png`` once 8 s of telemetry
  have been plotted;
* ``KARDAN_QUIT_AFTER_S=seconds`` quit by itself after that many seconds; with a screenshot
  asked for, not before it is taken (a slow start on a loaded machine would otherwise grab
  an empty window), at most ``SCREENSHOT_WAIT_S`` after the start (then it grabs what there is).
"""

from __future__ import annotations

import os
import sys

from PySide6.QtCore import QTimer
from PySide6.QtGui import QIcon
from PySide6.QtWidgets import QApplication

from app.core.links import Link
from app.core.session import Session
from app.core.settings import Settings
from app.qt.main_window import MainWindow
from assets import asset_path

ICON = asset_path("icons", "kardan.svg")
#: the longest a scripted run (KARDAN_QUIT_AFTER_S) waits for its screenshot
SCREENSHOT_WAIT_S = 120.0


def run(link: str = "sim", baud: int | None = None, speed: float = 1.0, telemetry_hz: int | None = None,
        log_dir: str | None = None) -> int:
    """Open the main window on ``link`` and run the Qt event loop; returns the exit code.

    ``log_dir``: where the sessions of this window are recorded (default: the data dir).

    ``baud`` and ``telemetry_hz`` default to the last ones used (settings), else 921600 and
    100 Hz on sim / 50 Hz (the device's power-up rate) elsewhere.
    """
    link = Link.parse(link)
    traits = link.traits
    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("Kardan")
    app.setStyle("Fusion")
    app.setWindowIcon(QIcon(str(ICON)))
    settings = Settings()
    if baud is None:
        baud = int(settings.get("baud", 921600))
    if telemetry_hz is None:
        telemetry_hz = int(settings.get("telemetry_hz", 100 if traits.simulator else 50))
    # sim and replay links are paced by the wall clock times this speed
    open_kwargs = {"speed": speed} if traits.takes_speed else {}
    if log_dir is not None:
        open_kwargs["log_dir"] = log_dir
    session = Session(str(link), baud=baud, telemetry_hz=telemetry_hz, **open_kwargs)
    window = MainWindow(session, settings)
    window.show()
    session.connect()

    screenshot = os.environ.get("KARDAN_SCREENSHOT")
    quit_after = os.environ.get("KARDAN_QUIT_AFTER_S")
    shot = {"done": False}

    def grab() -> None:
        if screenshot and not shot["done"]:
            shot["done"] = True
            tmp = screenshot + ".tmp.png"
            window.grab().save(tmp)
            os.replace(tmp, screenshot)  # appears whole, for a script polling for it

    if screenshot:
        poll = QTimer(window)

        def check() -> None:
            t = session.store.telemetry.window()[0]
            if t.size and t[-1] - t[0] >= 8.0 and window.plot_panel.frames > 10:
                poll.stop()
                grab()
        poll.timeout.connect(check)
        poll.start(200)
    if quit_after:
        def finish() -> None:
            grab()
            window.close()
            app.quit()

        def quit_when_shot() -> None:
            if shot["done"] or not screenshot:
                finish()
            else:
                QTimer.singleShot(200, quit_when_shot)

        QTimer.singleShot(int(float(quit_after) * 1000), quit_when_shot)
        if screenshot:
            QTimer.singleShot(int(max(SCREENSHOT_WAIT_S, float(quit_after)) * 1000), finish)
    return app.exec()
