"""Edges of the gains model and gain-set files that mutation testing found untested."""

import pytest

from app.core.gains import GainEntry, GainState, GainTable, diff_gain_sets, load_gain_set
from protocol.types import Gain, GainKey, all_gain_keys

KEY = GainKey("VEL", "ROLL", "N")


def test_an_entry_never_read_shows_nothing_and_does_not_differ_from_flash():
    entry = GainEntry(KEY)
    assert entry.term("K") is None and entry.term("Ti") is None
    assert not entry.differs_from_flash("K")
    confirmed_only = GainEntry(KEY, GainState.CONFIRMED, confirmed=Gain(1.0, 0.05))
    assert not confirmed_only.differs_from_flash("K")  # flash unknown: no marker
    flash_only = GainEntry(KEY, flash=Gain(1.0, 0.05))
    assert not flash_only.differs_from_flash("K")


def test_flash_comparison_tolerances():
    near_zero = GainEntry(KEY, GainState.CONFIRMED, confirmed=Gain(1.0, 0.05, 0.0), flash=Gain(1.0, 0.05, 1e-13))
    assert not near_zero.differs_from_flash("Td")  # within the absolute 1e-12
    relative = GainEntry(KEY, GainState.CONFIRMED, confirmed=Gain(1000.0, 0.05), flash=Gain(1000.0000001, 0.05))
    assert not relative.differs_from_flash("K")  # 1e-10 relative
    real = GainEntry(KEY, GainState.CONFIRMED, confirmed=Gain(1.0, 0.05), flash=Gain(1.001, 0.05))
    assert real.differs_from_flash("K") and not real.differs_from_flash("Ti")


def test_table_starts_with_every_key_unknown_and_clears_reasons():
    table = GainTable()
    entries = table.entries()
    assert sorted(entries) == sorted(all_gain_keys()) and all(e.key == k for k, e in entries.items())
    assert all(e.state is GainState.UNKNOWN for e in entries.values())
    assert table.same_both_directions is False and table.edit_targets(KEY) == [KEY]
    table.reject(KEY, Gain(5000.0, 0.0), "RANGE")
    table.mark_pending(KEY, Gain(2.0, 0.0))
    assert table.entry(KEY).reason == "" and table.entry(KEY).state is GainState.PENDING
    table.reject(KEY, Gain(5000.0, 0.0), "RANGE")
    table.confirm(KEY, Gain(2.0, 0.0))
    assert table.entry(KEY).reason == "" and table.entry(KEY).confirmed == Gain(2.0, 0.0)


@pytest.mark.parametrize("text,message", [
    ("POS = 1\n", "POS: expected a table of axes"),
    ("[POS]\nPITCH = 1\n", "POS.PITCH: expected a table of directions"),
    ("[POS.PITCH]\nP = 1\n", "POS.PITCH.P: expected K, Ti_s, Td_s"),
    ("[POS.PITCH.P]\nK = 1\nKp = 2\nKi = 3\n", "POS.PITCH.P: unknown term(s) Ki, Kp"),
    ("[POS.PITCH.P]\nTi_s = 1\n", "POS.PITCH.P: K is missing"),
])
def test_bad_gain_files_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "set.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_gain_set(path)
    assert str(info.value) == f"{path}: {message}"


def test_unreadable_gain_file_names_the_file(tmp_path):
    path = tmp_path / "a-folder.toml"
    path.mkdir()  # read_text raises IsADirectoryError (an OSError)
    with pytest.raises(ValueError) as info:
        load_gain_set(path)
    assert str(info.value).startswith(f"{path}: cannot read: ")


def test_ti_and_td_default_to_zero(tmp_path):
    path = tmp_path / "k-only.toml"
    path.write_text("[POS.PITCH.P]\nK = 20\n")
    assert load_gain_set(path) == {GainKey("POS", "PITCH", "P"): Gain(20.0, 0.0, 0.0)}


def test_diff_of_gain_sets_tolerances_and_missing_keys():
    a = {KEY: Gain(1.0, 0.05, 0.0)}
    b = {KEY: Gain(1.05, 0.05, 1e-13), GainKey("POS", "YAW", "P"): Gain(40.0, 0.0, 0.0)}
    rows = diff_gain_sets(a, b)
    assert (KEY, "K", 1.0, 1.05) in rows and not any(r[:2] == (KEY, "Td") for r in rows)  # 1e-13 is equal
    assert [r for r in rows if r[0] == GainKey("POS", "YAW", "P")] == [
        (GainKey("POS", "YAW", "P"), t, None, v) for t, v in (("K", 40.0), ("Ti", 0.0), ("Td", 0.0))]
    assert diff_gain_sets(a, b, rel_tol=0.1)[0][1:] != ("K", 1.0, 1.05)  # 5 % apart is equal at 10 %
    assert not any(r[:2] == (KEY, "K") for r in diff_gain_sets(a, b, rel_tol=0.1))
