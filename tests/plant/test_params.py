"""Parameter files: the shared schema, validation errors that name the key, payloads."""

import hashlib
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from plant.params import DEFAULT_END_STOPS, EndStop, ParamsError, load_params, params_from_dict
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
SHARED = ROOT.parent / "shared" / "seed" / "proposed-params.toml"


def _doc():
    return tomllib.loads((ROOT / "assets" / "gimbal.toml").read_text())


def _keys(doc, prefix=""):
    out = set()
    for k, v in doc.items():
        out.add(prefix + k)
        if isinstance(v, dict):
            out |= _keys(v, prefix + k + ".")
    return out


#: sha256 of the parsed ../shared/seed/proposed-params.toml (canonical JSON), as shipped with the
#: project: assets/gimbal.toml must hold exactly these values even where shared/ is not beside it
PROPOSED_PARAMS_SHA256 = "2aacd7d0703a01a24671300113e237d5ca5b4d8cb19118e1309f79cfbda85a0f"


def _digest(doc) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def test_default_file_has_the_shared_schema_and_values():
    ours = _doc()
    stops = ours.pop("end_stops")  # Kardan's one table beyond the shared schema
    assert set(stops) == {"yaw", "roll", "pitch"}
    assert _digest(ours) == PROPOSED_PARAMS_SHA256
    # a few SEED values in plain sight (Table 2.1 friction, Table 3.1 hardware PI, h3 lever arm)
    assert ours["friction"]["yaw"] == {"tau_f_pos": 0.45, "tau_f_neg": 0.47, "mu_pos": 0.045, "mu_neg": 0.045}
    assert ours["control"]["vel_pi_real"]["pitch_pos"] == [0.08, 0.01] and ours["geometry"]["h3"] == 0.04
    faithful = tomllib.loads((ROOT / "assets" / "gimbal-seed-faithful.toml").read_text())
    assert _keys(faithful) == _keys(ours) | _keys({"end_stops": stops})
    assert faithful["armature"] == {"yaw": 0.0, "roll": 0.0, "pitch": 0.0}


def test_shared_proposed_params_are_the_ones_shipped():
    if not SHARED.exists():
        pytest.skip(f"{SHARED} is not beside this checkout")
    assert _digest(tomllib.loads(SHARED.read_text())) == PROPOSED_PARAMS_SHA256


def test_presets_load():
    assert load_params().armature_kg_m2[0] == pytest.approx(0.036125)
    assert load_params("seed-faithful").armature_kg_m2 == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "mutate, key, reason",
    [
        (lambda d: d["body2"].pop("mass"), "body2.mass", "missing key"),
        (lambda d: d["body1"].__setitem__("mass", -1.0), "body1.mass", "out of range"),
        (lambda d: d["friction"]["roll"].__setitem__("mu_neg", "fast"), "friction.roll.mu_neg", "must be a number"),
        (lambda d: d["geometry"].__setitem__("l3", 0.1), "geometry.l3", "unknown key"),
        (lambda d: d["body3"].__setitem__("inertia", [[1, 0, 0], [0, 1, 0], [0, 0, 5]]), "body3.inertia",
         "triangle"),
        (lambda d: d["body3"].__setitem__("inertia", [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "body3.inertia",
         "symmetric"),
        (lambda d: d["control"]["vel_pi_real"].pop("yaw_neg"), "control.vel_pi_real.yaw_neg", "missing key"),
        (lambda d: d["motor"]["pitch"].__setitem__("gear_ratio", 0), "motor.pitch.gear_ratio", "out of range"),
        (lambda d: d["sensors"].__setitem__("encoder_bits", 10.5), "sensors.encoder_bits", "integer"),
        (lambda d: d.pop("supply"), "supply", "missing table"),
        (lambda d: d["end_stops"]["pitch"].__setitem__("min_rad", 0.2), "end_stops.pitch.min_rad", "out of range"),
        (lambda d: d["end_stops"]["roll"].pop("damping_nm_s_rad"), "end_stops.roll.damping_nm_s_rad", "missing key"),
        (lambda d: d["end_stops"]["yaw"].__setitem__("stiffness_nm_rad", -5), "end_stops.yaw.stiffness_nm_rad",
         "out of range"),
        (lambda d: d["end_stops"].__setitem__("tilt", {"min_rad": -1}), "end_stops.tilt", "unknown key"),
        (lambda d: d["end_stops"]["yaw"].__setitem__("max_deg", 180), "end_stops.yaw.max_deg", "unknown key"),
    ],
)
def test_bad_values_name_the_key(mutate, key, reason):
    doc = _doc()
    mutate(doc)
    with pytest.raises(ParamsError) as info:
        params_from_dict(doc, "bad.toml")
    msg = str(info.value)
    assert msg.startswith("bad.toml: ") and key in msg and reason in msg and "\n" not in msg


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ParamsError, match="file not found"):
        load_params(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[geometry\nl1 = 1\n")
    with pytest.raises(ParamsError, match="not valid TOML"):
        load_params(broken)


def test_cli_reports_bad_file_in_one_line(tmp_path):
    doc = (ROOT / "assets" / "gimbal.toml").read_text().replace("mass = 0.24", "mass = -0.24")
    bad = tmp_path / "bad.toml"
    bad.write_text(doc)
    proc = subprocess.run(
        [sys.executable, "-m", "app", "plant", "step", "--axis", "pitch", "--volts", "8.5", "--duration", "0.1",
         "--params", str(bad)],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "body2.mass" in proc.stderr and "Traceback" not in proc.stderr


def test_payload_parallel_axis():
    p = load_params()
    loaded = p.with_payload(0.3, com_m=(0.0, 0.0, 0.02), box_m=(0.1, 0.06, 0.05))
    b3, b3p = p.bodies[2], loaded.bodies[2]
    assert b3p.mass_kg == pytest.approx(b3.mass_kg + 0.3)
    c = (b3.mass_kg * b3.com + 0.3 * np.array([0, 0, 0.02])) / b3p.mass_kg
    assert np.allclose(b3p.com, c)
    # the inertia about the frame-3 origin is the sum of both bodies' inertias about it
    def about_origin(m, com, i_cm):
        return i_cm + m * (com @ com * np.eye(3) - np.outer(com, com))
    box = 0.3 / 12 * np.diag([0.06**2 + 0.05**2, 0.1**2 + 0.05**2, 0.1**2 + 0.06**2])
    expected = about_origin(b3.mass_kg, b3.com, b3.inertia) + about_origin(0.3, np.array([0, 0, 0.02]), box)
    assert np.allclose(about_origin(b3p.mass_kg, b3p.com, b3p.inertia), expected)
    # replacing the payload does not stack payloads; removing it restores the body
    again = loaded.with_payload(0.1)
    assert again.bodies[2].mass_kg == pytest.approx(b3.mass_kg + 0.1)
    assert loaded.with_payload(0.0).bodies[2] == b3
    with pytest.raises(ParamsError, match="payload.mass"):
        p.with_payload(-1)


def test_end_stops_load_and_default_when_the_table_is_left_out(tmp_path):
    p = load_params()
    assert p.end_stops[2] == EndStop(-1.63, 1.03, 500.0, 1.0)
    assert load_params("seed-faithful").end_stops == p.end_stops
    # the files carry the documented defaults: software limit widened by 0.03 rad
    assert p.end_stops == DEFAULT_END_STOPS
    doc = _doc()
    del doc["end_stops"]["roll"]
    assert params_from_dict(doc).end_stops[1] == DEFAULT_END_STOPS[1]
    del doc["end_stops"]
    assert params_from_dict(doc).end_stops == DEFAULT_END_STOPS
    # a file of the shared schema (no end stops table, as ../shared/seed/proposed-params.toml)
    text = (ROOT / "assets" / "gimbal.toml").read_text()
    bare = tmp_path / "shared-schema.toml"
    bare.write_text(text[:text.index("[end_stops.yaw]")])
    assert "end_stops" not in tomllib.loads(bare.read_text())
    assert load_params(bare).end_stops == DEFAULT_END_STOPS


@pytest.mark.parametrize("data", [
    "# utf-16 with BOM\n[meta]\n".encode("utf-16"),
    bytes(range(256)),
])
def test_binary_or_utf16_file_is_a_one_line_error_naming_the_file(tmp_path, data):
    path = tmp_path / "gimbal.toml"
    path.write_bytes(data)
    with pytest.raises(ParamsError) as info:
        load_params(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "UTF-8" in msg and "\n" not in msg


def test_without_payload_is_public_and_restores_the_bare_gimbal():
    p = load_params()
    assert p.without_payload() is p
    loaded = p.with_payload(0.3, box_m=(0.1, 0.06, 0.05))
    bare = loaded.without_payload()
    assert bare.payload is None and bare.bodies == p.bodies and bare == p
