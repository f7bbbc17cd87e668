"""Record -> export -> re-import gives the same samples, in every format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.core import export as ex
from app.core import recording as rec
from tests.support.synthetic import synthetic_frames


@pytest.fixture
def session_path(tmp_path):
    frames = synthetic_frames(700, seed=5)
    # drop a few $R frames so some rows carry NaN references
    frames = [f for i, f in enumerate(frames) if not (f[2].startswith(b"$R,") and 100 <= i <= 120)]
    r = rec.SessionRecorder(tmp_path / "s.kdlog", meta={"link": "sim", "protocol": "uart"})
    for t, _k, raw in frames:
        r.write_frame("rx", raw, t)
    r.write_frame("tx", b"$SP,JPOS,0,0,0.785*00\r\n", 3.0)
    r.write_event("gain", 3.5, key="VEL.ROLL.P", K=0.8, Ti_s=0.05, Td_s=0.0)
    r.close()
    return r.path


def _same(cols, telem, *, rx_atol=5e-7):
    for c in rec.COLUMNS:
        got, want = np.asarray(cols[c], float), np.asarray(telem.columns[c], float)
        assert got.shape == want.shape, c
        if c == "t_rx_s":
            np.testing.assert_allclose(got, want, atol=rx_atol, rtol=0)
        else:
            np.testing.assert_array_equal(got, want, err_msg=c)


def test_csv_round_trip_and_sidecars(session_path, tmp_path):
    telem = ex.load_telemetry(session_path)
    assert np.isnan(telem.columns["theta_ref_yaw_rad"]).sum() > 0
    files = ex.export_session(session_path, "csv", tmp_path / "out.csv")
    assert [f.name for f in files] == ["out.csv", "out.events.csv", "out.status.csv"]
    header = files[0].read_text().splitlines()[0]
    assert header.split(",")[:4] == ["t_s", "tick", "t_rx_s", "theta_yaw_rad"]
    _same(ex.read_csv(files[0]), telem)
    events = files[1].read_text().splitlines()
    assert events[0] == "t_s,t_mono_s,type,json"
    assert any(",gain," in line and "VEL.ROLL.P" in line for line in events)
    assert any(",tx," in line and "SP,JPOS" in line for line in events)
    assert len(files[2].read_text().splitlines()) == 1 + 7  # 700 ticks -> $S at 0,100..600


def test_mat_round_trip(session_path, tmp_path):
    import scipy.io

    telem = ex.load_telemetry(session_path)
    (out,) = ex.export_session(session_path, "mat", tmp_path / "out.mat")
    m = scipy.io.loadmat(out, squeeze_me=True, struct_as_record=False)
    _same({c: getattr(m["telemetry"], c) for c in rec.COLUMNS}, telem, rx_atol=0)
    events = [json.loads(e) for e in m["events_json"]]
    assert any(e["type"] == "gain" for e in events)
    assert json.loads(m["meta_json"])["columns"]["omega_yaw_rad_s"] == "rad/s"


def test_h5_round_trip(session_path, tmp_path):
    import h5py

    telem = ex.load_telemetry(session_path)
    (out,) = ex.export_session(session_path, "h5", tmp_path / "out.h5")
    with h5py.File(out) as f:
        _same({c: f["telemetry"][c][()] for c in rec.COLUMNS}, telem, rx_atol=0)
        assert f["telemetry/theta_pitch_rad"].attrs["unit"] == "rad"
        assert any(json.loads(e)["type"] == "gain" for e in f["events"].asstr()[()])
        assert f["status/mode"][0] == b"JPOS"


def test_mcap_round_trip(session_path, tmp_path):
    from mcap.reader import make_reader

    telem = ex.load_telemetry(session_path)
    (out,) = ex.export_session(session_path, "mcap", tmp_path / "out.mcap")
    _same(ex.read_mcap_telemetry(out), telem, rx_atol=0)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(topics) == {"/kardan/telemetry", "/kardan/status", "/kardan/events"}
    assert all(s.encoding == "jsonschema" for s in topics.values())


def test_format_fixed_matches_printf():
    rng = np.random.default_rng(0)
    n = rng.integers(-40000, 40000, 2000)
    x = n / 1e4
    chars, _ = ex.format_fixed(x, 4)
    got = [bytes(r[r != 0]).decode() for r in chars]
    assert got == [f"{v:.4f}" for v in x]
    chars0, _ = ex.format_fixed(np.array([0.0, -1000.0, 7.0, 123456.0]), 0)
    assert [bytes(r[r != 0]).decode() for r in chars0] == ["0", "-1000", "7", "123456"]


def test_bad_format_and_bad_file(session_path, tmp_path):
    with pytest.raises(ValueError, match="unknown export format"):
        ex.export_session(session_path, "xls", tmp_path / "o.xls")
    junk = tmp_path / "junk.kdlog"
    junk.write_bytes(b"not a session")
    with pytest.raises(ValueError, match="not a Kardan session"):
        ex.export_session(junk, "csv", tmp_path / "o.csv")


# -- one registry of formats: CLI, window and docs come from it ------------------------------
def test_registry_is_the_cli_choices_and_the_docs_table(session_path, tmp_path, capsys):
    from app.cli import build_parser
    from tests.support.cli import run
    from tests.support.paths import REPO_ROOT

    names = [f.name for f in ex.EXPORT_FORMATS]
    assert names == list(ex.FORMATS) == ["csv", "mat", "h5", "mcap"]
    assert len(set(names)) == len(names) and all(f.extension.startswith(".") for f in ex.EXPORT_FORMATS)
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    to = next(a for a in sub.choices["export"]._actions if a.dest == "to")
    assert list(to.choices) == names
    # the docs table is exactly the registry's, row for row
    docs = (REPO_ROOT / "docs" / "log-format.md").read_text(encoding="utf-8")
    assert ex.format_table() in docs
    rows = [line for line in docs.splitlines() if line.startswith("| `") and "| `OUT." in line]
    assert [r.split("`")[1] for r in rows] == names
    # every entry exports, to the default name with its extension
    for spec in ex.EXPORT_FORMATS:
        code, out, err = run(capsys, "export", str(session_path), "--to", spec.name.upper())
        assert code == 0, err
        assert out.splitlines()[0] == str(session_path.with_suffix(spec.extension))
    assert ex.export_format("MCAP").writer is ex.write_mcap
    with pytest.raises(ValueError, match="choose one of csv, mat, h5, mcap"):
        ex.export_format("xls")


def test_a_new_format_is_one_entry(session_path, tmp_path, monkeypatch):
    def write_json(telem, out, meta):
        out.write_text(json.dumps({"rows": len(telem), **meta}))
        return [out]

    extra = ex.ExportFormat("json", ".json", write_json, "rows and metadata as JSON")
    monkeypatch.setattr(ex, "EXPORT_FORMATS", (*ex.EXPORT_FORMATS, extra))
    (out,) = ex.export_session(session_path, "json", tmp_path / "o.json")
    assert json.loads(out.read_text())["rows"] == 700
    assert "| `json` | `OUT.json` | rows and metadata as JSON |" in ex.format_table()

