"""Gains editor: 12 gain sets (loop x axis x direction) x (K, Ti, Td), honest about state.

A cell is sent when its edit is committed (Enter, Tab or focus out), never per keystroke;
the session's worker sends it and reads it back.  Colours: confirmed (read back) plain,
pending yellow, rejected red with the NAK reason (the confirmed value stays), a value
that differs from flash in bold blue with a dot.
"""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtGui import QBrush, QColor, QFont
from PySide6.QtWidgets import (
    QAbstractItemView,
    QCheckBox,
    QDialog,
    QFileDialog,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.core.gains import (
    TERM_FIELDS,
    GainState,
    diff_gain_sets,
    load_gain_set,
    save_gain_set,
    with_term,
)
from app.qt.status import show_in_window
from protocol.types import TERMS, Gain, GainKey, all_gain_keys

TERM_HEADERS = {"K": "K", "Ti": "Ti [s]", "Td": "Td [s]"}
STATE_COL = len(TERMS)
COLOURS = {
    GainState.PENDING: QColor("#6b5a12"),
    GainState.REJECTED: QColor("#7a1f1f"),
    GainState.CONFIRMED: QColor("#1d3b25"),
    GainState.UNKNOWN: QColor("#2a2a2a"),
}
FLASH_COLOUR = QColor("#7fb8ff")


def format_value(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


def key_label(key: GainKey) -> str:
    return f"{key.loop} {key.axis.lower()} {'+' if key.direction == 'P' else '−'}"


class GainsPanel(QWidget):
    """Editor bound to ``session.gains`` (the model) and ``session`` (the commands).

    Parameters
    ----------
    session : app.core.session.Session
    bridge : app.qt.bridge.SessionBridge
        Delivers the model's change events on the GUI thread.
    """

    def __init__(self, session, bridge, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.model = session.gains
        self.keys = all_gain_keys()
        self._row = {key: i for i, key in enumerate(self.keys)}
        self._build()
        bridge.event_received.connect(self._on_event)
        self.refresh()

    def _build(self) -> None:
        self.table = QTableWidget(len(self.keys), len(TERMS) + 1)
        self.table.setHorizontalHeaderLabels([TERM_HEADERS[t] for t in TERMS] + ["state"])
        self.table.setVerticalHeaderLabels([key_label(k) for k in self.keys])
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.table.horizontalHeader().setSectionResizeMode(STATE_COL, QHeaderView.ResizeMode.ResizeToContents)
        self.table.verticalHeader().setDefaultSectionSize(20)
        self.table.setMinimumHeight(20 * len(self.keys) + 28)  # all 12 rows without scrolling
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.DoubleClicked
                                   | QAbstractItemView.EditTrigger.EditKeyPressed
                                   | QAbstractItemView.EditTrigger.AnyKeyPressed)
        for row in range(len(self.keys)):
            for col in range(len(TERMS)):
                item = QTableWidgetItem("")
                item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                self.table.setItem(row, col, item)
            state = QTableWidgetItem("")
            state.setFlags(Qt.ItemFlag.ItemIsEnabled | Qt.ItemFlag.ItemIsSelectable)
            self.table.setItem(row, STATE_COL, state)
        # itemChanged fires when the editor commits, not per keystroke
        self.table.itemChanged.connect(self._item_changed)

        self.lock_box = QCheckBox("Same for both directions")
        self.lock_box.setToolTip("An edit of the + set also sends the − set, and the other way round")
        self.lock_box.toggled.connect(self._set_lock)
        buttons = QHBoxLayout()
        self.read_button = QPushButton("Read all")
        self.read_button.clicked.connect(self.session.read_all_gains)
        self.save_flash_button = QPushButton("Save to flash")
        self.save_flash_button.clicked.connect(self.session.save_gains)
        self.load_flash_button = QPushButton("Load from flash")
        self.load_flash_button.clicked.connect(self.session.load_gains)
        self.defaults_button = QPushButton("Factory defaults")
        self.defaults_button.clicked.connect(self.session.default_gains)
        for b in (self.read_button, self.save_flash_button, self.load_flash_button, self.defaults_button):
            buttons.addWidget(b)
        files = QHBoxLayout()
        self.save_set_button = QPushButton("Save set…")
        self.save_set_button.setToolTip("Write the confirmed gains to a TOML file")
        self.save_set_button.clicked.connect(self._ask_save_set)
        self.load_set_button = QPushButton("Load set…")
        self.load_set_button.setToolTip("Send every gain of a TOML file to the device")
        self.load_set_button.clicked.connect(self._ask_load_set)
        self.diff_button = QPushButton("Diff…")
        self.diff_button.setToolTip("Compare a TOML file with the device (pick one file) or two files")
        self.diff_button.clicked.connect(self._ask_diff)
        files.addWidget(self.lock_box)
        files.addStretch(1)
        for b in (self.save_set_button, self.load_set_button, self.diff_button):
            files.addWidget(b)
        legend = QLabel("<span style='background:#1d3b25'>&nbsp;confirmed&nbsp;</span> "
                        "<span style='background:#6b5a12'>&nbsp;pending&nbsp;</span> "
                        "<span style='background:#7a1f1f'>&nbsp;rejected&nbsp;</span> "
                        "<span style='color:#7fb8ff'><b>•&nbsp;differs from flash</b></span>")
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        layout.addWidget(legend)
        layout.addWidget(self.table, 1)
        layout.addLayout(files)
        layout.addLayout(buttons)

    # -- model -> view -------------------------------------------------------------------
    def _on_event(self, event: str, payload) -> None:
        if event == "gains":
            self.refresh(payload)
        elif event == "capabilities":
            self.apply_capabilities(payload)

    def refresh(self, keys=None) -> None:
        """Redraw rows from the model (all, or the changed ``keys``)."""
        self.table.blockSignals(True)  # model echoes must not look like user edits
        try:
            for key in keys if keys is not None else self.keys:
                self._refresh_row(key)
        finally:
            self.table.blockSignals(False)

    def _refresh_row(self, key: GainKey) -> None:
        entry = self.model.entry(key)
        row = self._row[key]
        background = QBrush(COLOURS[entry.state])
        for col, term in enumerate(TERMS):
            item = self.table.item(row, col)
            if self.table.currentItem() is item and self.table.isPersistentEditorOpen(item):
                continue
            differs = entry.differs_from_flash(term)
            text = format_value(entry.term(term))
            item.setText(text + (" •" if differs else ""))
            item.setBackground(background)
            font = QFont(item.font())
            font.setBold(differs)
            font.setItalic(entry.state is GainState.PENDING)
            item.setFont(font)
            item.setForeground(QBrush(FLASH_COLOUR) if differs else QBrush())
            tips = []
            if differs:
                tips.append(f"flash holds {format_value(getattr(entry.flash, TERM_FIELDS[term]))}")
            if entry.state is GainState.REJECTED and entry.rejected is not None:
                tips.append(f"device refused {format_value(getattr(entry.rejected, TERM_FIELDS[term]))}: "
                            f"{entry.reason}; the value shown is still in force")
            item.setToolTip("\n".join(tips))
        state_item = self.table.item(row, STATE_COL)
        text = {GainState.UNKNOWN: "not read", GainState.CONFIRMED: "confirmed",
                GainState.PENDING: "pending…", GainState.REJECTED: f"rejected: {entry.reason}"}[entry.state]
        if any(entry.differs_from_flash(t) for t in TERMS):
            text += " ≠ flash"
        # a long client message must not squeeze the value columns; the tooltip has it all
        state_item.setText(text if len(text) <= 30 else text[:29] + "…")
        state_item.setBackground(background)
        state_item.setToolTip(text)

    def cell_state(self, key: GainKey) -> GainState:
        return self.model.entry(key).state

    def cell_text(self, key: GainKey, term: str) -> str:
        return self.table.item(self._row[key], TERMS.index(term)).text()

    # -- view -> session -----------------------------------------------------------------------
    def _item_changed(self, item: QTableWidgetItem) -> None:
        row, col = item.row(), item.column()
        if col >= len(TERMS):
            return
        key, term = self.keys[row], TERMS[col]
        text = item.text().replace("•", "").strip().replace(",", ".")
        try:
            value = float(text)
        except ValueError:
            self._message(f"{key} {term}: {text!r} is not a number")
            self.refresh([key])
            return
        self.edit(key, term, value)

    def edit(self, key: GainKey, term: str, value: float) -> None:
        """Send one term (the rest of the set as confirmed); the device has the last word."""
        entry = self.model.entry(key)
        base = entry.confirmed or entry.pending or Gain(0.0, 0.0, 0.0)
        self.session.set_gain(key, with_term(base, term, value))

    def _set_lock(self, on: bool) -> None:
        self.model.same_both_directions = bool(on)

    def apply_capabilities(self, caps: dict) -> None:
        """Grey out what the client cannot do, with its reason as the tooltip."""
        gains_reason, flash_reason = caps.get("GAINS"), caps.get("FLASH")
        for w in (self.table, self.read_button, self.defaults_button, self.load_set_button):
            w.setEnabled(gains_reason is None)
            w.setToolTip(gains_reason or w.toolTip())
        for w in (self.save_flash_button, self.load_flash_button):
            w.setEnabled(flash_reason is None and gains_reason is None)
            w.setToolTip(flash_reason or gains_reason or "")

    # -- files -------------------------------------------------------------------------------
    def _ask_save_set(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save gain set", "gains.toml", "TOML (*.toml)")
        if path:
            self.save_set(path)

    def save_set(self, path: str) -> None:
        gains = self.model.confirmed_set()
        if not gains:
            self._message("no confirmed gains to save yet (connect and read them first)")
            return
        try:
            save_gain_set(path, gains)
        except OSError as exc:
            self._message(f"cannot write {path}: {exc}")

    def _ask_load_set(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load gain set", "", "TOML (*.toml)")
        if path:
            self.load_set(path)

    def load_set(self, path: str) -> None:
        try:
            gains = load_gain_set(path)
        except ValueError as exc:
            self._message(str(exc))
            return
        self.session.apply_gain_set(gains)

    def _ask_diff(self) -> None:
        paths, _ = QFileDialog.getOpenFileNames(self, "Diff gain sets (one file: against the device)", "",
                                                "TOML (*.toml)")
        if paths:
            self.show_diff(paths[:2])

    def show_diff(self, paths: list[str]) -> QDialog | None:
        try:
            sets = [(p, load_gain_set(p)) for p in paths]
        except ValueError as exc:
            self._message(str(exc))
            return None
        if len(sets) == 1:
            sets.insert(0, ("device", self.model.confirmed_set()))
        (name_a, a), (name_b, b) = sets[0], sets[1]
        rows = diff_gain_sets(a, b)
        dialog = QDialog(self)
        dialog.setWindowTitle("Gain set diff")
        table = QTableWidget(len(rows), 4, dialog)
        table.setHorizontalHeaderLabels(["gain", "term", name_a, name_b])
        table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        for i, (key, term, va, vb) in enumerate(rows):
            for j, text in enumerate((str(key), term, format_value(va) or "—", format_value(vb) or "—")):
                table.setItem(i, j, QTableWidgetItem(text))
        layout = QVBoxLayout(dialog)
        layout.addWidget(QLabel(f"{len(rows)} term(s) differ" if rows else "the two sets are identical"))
        layout.addWidget(table)
        dialog.resize(620, 400)
        dialog.setModal(False)
        dialog.show()
        self.diff_dialog = dialog
        return dialog

    def _message(self, text: str) -> None:
        show_in_window(self, text, error=True)
        self.last_message = text

