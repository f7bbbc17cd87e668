"""GainTable states, both-directions lock, gain-set files and diffs."""

import pytest

from app.core.gains import (
    GainState,
    GainTable,
    diff_gain_sets,
    load_gain_set,
    mirror_key,
    save_gain_set,
    with_term,
)
from protocol.types import Gain, GainKey, all_gain_keys

KEY = GainKey("VEL", "PITCH", "P")


def test_pending_then_confirmed_then_rejected_keeps_the_confirmed_value():
    table = GainTable()
    changed = []
    table.add_listener(changed.append)
    assert table.entry(KEY).state is GainState.UNKNOWN
    table.mark_pending(KEY, Gain(1.0, 0.1))
    assert table.entry(KEY).state is GainState.PENDING and table.entry(KEY).term("K") == 1.0
    table.confirm(KEY, Gain(1.0, 0.1))
    table.mark_pending(KEY, Gain(5000.0, 0.1))
    table.reject(KEY, Gain(5000.0, 0.1), "RANGE")
    entry = table.entry(KEY)
    assert entry.state is GainState.REJECTED and entry.reason == "RANGE"
    assert entry.term("K") == 1.0 and entry.rejected.K == 5000.0
    assert changed == [[KEY]] * 4


def test_differs_from_flash_per_term():
    table = GainTable()
    table.confirm(KEY, Gain(1.0, 0.1, 0.0))
    table.flash_from_confirmed()
    assert not table.entry(KEY).differs_from_flash("K")
    table.confirm(KEY, Gain(2.0, 0.1, 0.0))
    entry = table.entry(KEY)
    assert entry.differs_from_flash("K") and not entry.differs_from_flash("Ti")
    table.flash_from_confirmed()
    assert not table.entry(KEY).differs_from_flash("K")


def test_lock_targets_both_directions():
    table = GainTable()
    assert table.edit_targets(KEY) == [KEY]
    table.same_both_directions = True
    assert table.edit_targets(KEY) == [KEY, GainKey("VEL", "PITCH", "N")]
    assert mirror_key(mirror_key(KEY)) == KEY


def test_with_term_replaces_one_term():
    assert with_term(Gain(1.0, 2.0, 3.0), "Ti", 0.5) == Gain(1.0, 0.5, 3.0)


def test_gain_set_round_trip(tmp_path):
    gains = {k: Gain(1.0 + i, 0.01 * i, 0.001 * i) for i, k in enumerate(all_gain_keys())}
    path = tmp_path / "g.toml"
    save_gain_set(path, gains)
    assert "[POS.PITCH.P]" in path.read_text()
    assert load_gain_set(path) == gains


@pytest.mark.parametrize("text, needle", [
    ("[POS.PITCH.P]\nK = 2000.0\n", "POS.PITCH.P: K=2000.0 outside"),
    ("[POS.PITCH.Q]\nK = 1.0\n", "POS.PITCH.Q: unknown gain key"),
    ("[POS.PITCH.P]\nKp = 1.0\n", "unknown term(s) Kp"),
    ("[POS.PITCH.P]\nTi_s = 1.0\n", "K is missing"),
    ("[POS.PITCH.P\nK=1", "not valid TOML"),
    ("", "holds no gains"),
])
def test_bad_gain_files_give_one_line_errors(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_gain_set(path)
    assert needle in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_diff_lists_changed_and_missing_terms():
    a = {KEY: Gain(1.0, 0.1, 0.0), GainKey("POS", "YAW", "N"): Gain(40.0, 0.0)}
    b = {KEY: Gain(1.0, 0.2, 0.0)}
    rows = diff_gain_sets(a, b)
    assert (KEY, "Ti", 0.1, 0.2) in rows
    assert (GainKey("POS", "YAW", "N"), "K", 40.0, None) in rows
    assert not any(r[0] == KEY and r[1] == "K" for r in rows)
    assert diff_gain_sets(b, b) == []
