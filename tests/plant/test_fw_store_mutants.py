"""The flash file's layout that mutation testing (scripts/mutation.py, target ``firmware``,
session 5) found untested: its keys are written sorted, whatever order the set comes in."""

import json

from plant.fw_gains import NvStore, factory_gains


def test_the_flash_file_lists_the_gains_sorted_by_key(tmp_path):
    path = tmp_path / "flash.json"
    gains = factory_gains()
    store = NvStore(path)
    store.write(dict(reversed(list(gains.items()))))
    text = path.read_text()
    keys = list(json.loads(text))
    assert keys == sorted(str(k) for k in gains)
    assert text.index(keys[0]) < text.index(keys[-1])
    assert text.startswith('{\n "')  # indent 1
