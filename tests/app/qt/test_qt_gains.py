"""GainsPanel on a Session over the fake client (real worker thread, real queued signals)."""

import pytest

from app.core.gains import GainState, load_gain_set, save_gain_set
from app.qt.bridge import SessionBridge
from app.qt.gains_panel import GainsPanel
from protocol.types import TERMS, Gain, GainKey

pytestmark = pytest.mark.gui
KEY = GainKey("POS", "PITCH", "P")
MIRROR = GainKey("POS", "PITCH", "N")


@pytest.fixture
def panel(qtbot, fake_session):
    bridge = SessionBridge(fake_session)
    panel = GainsPanel(fake_session, bridge)
    qtbot.addWidget(panel)
    qtbot.waitUntil(lambda: panel.cell_text(KEY, "K") == "10", timeout=30_000)
    return fake_session, panel


def type_into(panel, key, term, text):
    """Edit a cell the way a user does: the item changes when the editor commits."""
    item = panel.table.item(panel._row[key], TERMS.index(term))
    item.setText(text)


def test_edit_is_confirmed_by_read_back(qtbot, panel):
    session, p = panel
    type_into(p, KEY, "K", "25.5")
    qtbot.waitUntil(lambda: p.cell_state(KEY) is GainState.CONFIRMED and p.cell_text(KEY, "K") == "25.5 •",
                    timeout=30_000)
    assert session.fake.gains[KEY] == Gain(25.5, 0.0, 0.0)
    assert ("GAIN?", KEY) in session.fake.commands
    assert "confirmed" in p.table.item(p._row[KEY], 3).text() and "≠ flash" in p.table.item(p._row[KEY], 3).text()
    assert session.fake.gains[MIRROR].K == 10.0  # the other direction untouched without the lock


def test_rejected_value_shows_reason_and_old_value_stays(qtbot, panel):
    session, p = panel
    type_into(p, KEY, "Ti", "500")  # outside 0..100 s: the fake device NAKs RANGE
    # the model changes on the session's thread, the cell when the queued refresh has run: wait for both
    qtbot.waitUntil(lambda: p.cell_state(KEY) is GainState.REJECTED and p.cell_text(KEY, "Ti") == "0",
                    timeout=30_000)
    assert "rejected: NAK RANGE" in p.table.item(p._row[KEY], 3).text()
    assert "outside 0.0..100.0" in p.table.item(p._row[KEY], 3).toolTip()  # the whole reason
    assert "refused 500" in p.table.item(p._row[KEY], 1).toolTip()
    assert session.fake.gains[KEY].Ti_s == 0.0


def test_cell_shows_the_devices_value_not_the_typed_one(qtbot, panel):
    session, p = panel
    session.fake.device.clamp = True  # this device clamps out-of-range gains instead of NAKing
    type_into(p, KEY, "Ti", "500")
    qtbot.waitUntil(lambda: p.cell_state(KEY) is GainState.CONFIRMED and p.cell_text(KEY, "Ti") == "100 •",
                    timeout=30_000)
    assert session.gains.entry(KEY).confirmed == Gain(10.0, 100.0, 0.0) == session.fake.gains[KEY]
    type_into(p, KEY, "K", "25.1234567")  # the device keeps what its $GAIN reply carries
    qtbot.waitUntil(lambda: session.gains.entry(KEY).confirmed.K == 25.123457, timeout=30_000)
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "25.1235 •", timeout=30_000)


def test_not_a_number_is_a_message_and_nothing_is_sent(qtbot, panel):
    session, p = panel
    sent_before = len(session.fake.commands)
    type_into(p, KEY, "K", "fast")
    assert "not a number" in p.last_message
    assert p.cell_text(KEY, "K") == "10"
    session.wait_idle(30)
    assert len(session.fake.commands) == sent_before


def test_lock_sends_both_directions(qtbot, panel):
    session, p = panel
    p.lock_box.setChecked(True)
    type_into(p, KEY, "K", "12")
    qtbot.waitUntil(lambda: p.cell_text(MIRROR, "K") == "12 •", timeout=30_000)
    assert session.fake.gains[MIRROR].K == 12.0 and session.fake.gains[KEY].K == 12.0


def test_save_to_flash_clears_the_flash_marker_and_defaults_restore(qtbot, panel):
    session, p = panel
    type_into(p, KEY, "K", "30")
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "30 •", timeout=30_000)
    p.save_flash_button.click()
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "30", timeout=30_000)
    assert session.fake.flash[KEY].K == 30.0
    p.defaults_button.click()
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "10 •", timeout=30_000)  # factory != flash now
    p.load_flash_button.click()
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "30", timeout=30_000)


def test_gain_set_files_and_diff(qtbot, panel, tmp_path):
    session, p = panel
    path = tmp_path / "set.toml"
    p.save_set(str(path))
    saved = load_gain_set(path)
    assert saved[KEY] == Gain(10.0, 0.0, 0.0) and len(saved) == 12
    other = dict(saved)
    other[KEY] = Gain(44.0, 0.0, 0.0)
    save_gain_set(tmp_path / "other.toml", other)
    dialog = p.show_diff([str(tmp_path / "other.toml")])
    assert dialog.findChild(type(p.table)).rowCount() == 1
    p.load_set(str(tmp_path / "other.toml"))
    qtbot.waitUntil(lambda: session.fake.gains[KEY].K == 44.0, timeout=30_000)
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "44 •", timeout=30_000)
    (tmp_path / "bad.toml").write_text("[POS.PITCH.P]\nK = -1\n")
    p.load_set(str(tmp_path / "bad.toml"))
    assert "K=-1.0 outside" in p.last_message


def test_capabilities_grey_out_with_reason(panel):
    _, p = panel
    p.apply_capabilities({"GAINS": None, "FLASH": "no flash over MAVLink"})
    assert not p.save_flash_button.isEnabled()
    assert p.save_flash_button.toolTip() == "no flash over MAVLink"
    assert p.table.isEnabled()


def test_typing_sends_once_when_editing_finishes(qtbot, panel):
    from PySide6.QtCore import Qt
    from PySide6.QtWidgets import QLineEdit

    session, p = panel
    p.show()
    item = p.table.item(p._row[KEY], 0)
    p.table.setCurrentItem(item)
    p.table.editItem(item)
    editor = p.table.findChild(QLineEdit)
    assert editor is not None
    editor.selectAll()
    qtbot.keyClicks(editor, "33")
    session.wait_idle(30)
    assert not any(c[0] == "GAIN" for c in session.fake.commands)  # nothing per keystroke
    qtbot.keyClick(editor, Qt.Key.Key_Return)
    qtbot.waitUntil(lambda: p.cell_text(KEY, "K") == "33 •", timeout=30_000)
    assert [c for c in session.fake.commands if c[0] == "GAIN"] == [("GAIN", KEY, Gain(33.0, 0.0, 0.0))]
