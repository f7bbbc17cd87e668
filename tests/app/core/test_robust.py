"""kardan robust: the direct link, the cases, one code path with test run, Dask determinism."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.experiments import TestEngine, load_test_file
from app.core.gains import apply_and_confirm, load_gain_set, save_gain_set
from app.core.links import open_client
from app.core.robust import SweepRunner, build_case, grid_cases, lhs_cases, parse_vary, run_case, sweep_jobs
from app.core.robust.engine import CaseJob, run_batch
from app.core.robust.report import read_sweep, write_all
from app.core.testrun import run_tests
from plant.params import load_params
from protocol.types import Gain, GainKey

REPO = Path(__file__).resolve().parents[3]

SHORT = """
[meta]
name = "short"
[[test]]
name = "pos step roll"
kind = "step"
loop = "pos"
axis = "roll"
amplitude_deg = 20
pre_s = 0.3
duration_s = 0.8
limits = { overshoot_pct = { max = 5 }, rise_time_s = { max = 0.5 } }
[[test]]
name = "stab pitch"
kind = "stabilise"
axis = "pitch"
amplitude_deg = 5
freq_hz = 2
pre_s = 0.2
settle_s = 0.8
duration_s = 0.5
limits = { residual_peak_deg = { max = 3.0 } }
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("robust") / "short.toml"
    p.write_text(SHORT, encoding="utf-8")
    return p


def _metrics(results):
    return [(r.spec.name, r.metrics, r.passed) for r in results]


def test_direct_link_gives_the_metrics_of_the_sim_link(short):
    _meta, specs = load_test_file(short)
    got = []
    for link in ("sim", "direct"):
        client = open_client(link, record=False, seed=3)
        try:
            engine = TestEngine(client)
            got.append(_metrics(engine.run_all(specs)))
            engine.close()
        finally:
            client.close()
    assert got[0] == got[1]
    assert got[0][0][1]["rise_time_s"] > 0


def test_a_robust_case_equals_the_same_case_by_test_run(short, tmp_path):
    _meta, specs = load_test_file(short)
    case = {"payload_kg": 0.4, "vbat_v": 14.0, "friction_coulomb_scale_pitch": 1.5}
    gains = {GainKey.parse("POS.ROLL.P"): Gain(30.0, 0.0, 0.0), GainKey.parse("POS.ROLL.N"): Gain(30.0, 0.0, 0.0)}
    row = run_case(specs, load_params(), CaseJob(0, "g", gains, case), seed=5)
    # the same case through the recorded test run of `kardan test run` on a sim link
    setup = build_case(load_params(), specs, case)
    from app.core.links.sim import sim_transport
    from app.core.links.uart import uart_client
    from plant.device import SimulatedGimbal

    client = uart_client(sim_transport(SimulatedGimbal(setup.params, seed=5)))
    try:
        apply_and_confirm(client, gains)
        outcome = run_tests(client, setup.specs, link="sim", log_dir=tmp_path, plots=False)
    finally:
        client.close()
    for r in outcome.results:
        for key, value in r.metrics.items():
            if isinstance(value, float):
                assert math.isclose(row[f"{r.spec.name}.{key}"], value, rel_tol=0, abs_tol=0) or (
                    math.isnan(value) and math.isnan(row[f"{r.spec.name}.{key}"])), key
        assert row[f"{r.spec.name}.passed"] == r.passed
    assert row["passed"] == outcome.passed


def test_varied_quantities_change_the_plant():
    base = load_params()
    s = build_case(base, [], {"payload_kg": 0.5, "vbat_v": 14.5, "friction_viscous_scale_yaw": 2.0,
                              "armature_scale": 0.5, "encoder_bits": 12, "noise_scale": 0.0,
                              "gyro_bias_rad_s": 0.01})
    p = s.params
    assert p.payload["mass_kg"] == 0.5 and p.bodies[2].mass_kg == pytest.approx(base.bodies[2].mass_kg + 0.5)
    assert p.bodies[2].inertia[0, 0] > base.bodies[2].inertia[0, 0]  # a box, not a point at the CoM
    assert p.V_batt == 14.5 and p.sensors.encoder_bits == 12 and s.noise_scale == 0.0
    assert p.friction[0].mu_pos == 2 * base.friction[0].mu_pos and p.friction[1] == base.friction[1]
    assert p.armature_kg_m2[2] == pytest.approx(0.5 * base.armature_kg_m2[2])
    assert p.sensors.gyro_pitch_bias == 0.01


def test_grid_and_latin_hypercube():
    vs = [parse_vary("payload_kg=0:0.5:6"), parse_vary("vbat_v=14:17:3")]
    cases = grid_cases(vs)
    assert len(cases) == 18 and cases[0] == {"payload_kg": 0.0, "vbat_v": 14.0} and cases[-1]["vbat_v"] == 17.0
    a, b = lhs_cases(vs, 10, seed=4), lhs_cases(vs, 10, seed=4)
    assert a == b and a != lhs_cases(vs, 10, seed=5)
    strata = sorted(int(c["payload_kg"] / 0.05) for c in a)
    assert strata == list(range(10))  # one point in each tenth of the range
    for bad in ("payload_kg=1:0:3", "nope=0:1:2", "payload_kg=0:x:2", "payload_kg=-1:0:2"):
        with pytest.raises(ValueError, match="--vary"):
            parse_vary(bad)


def test_a_raising_case_is_a_row_and_the_batch_goes_on(short):
    _meta, specs = load_test_file(short)
    jobs = [CaseJob(0, "g", None, {"payload_kg": -1.0}), CaseJob(1, "g", None, {"vbat_v": 16.0})]
    rows = run_batch([s.as_dict() for s in specs], load_params(), jobs, 0)
    assert "payload" in rows[0]["error"] and rows[0]["payload_kg"] == -1.0 and rows[0]["passed"] is False
    assert rows[1]["error"] is None and "pos step roll.rise_time_s" in rows[1]


def test_dask_one_and_two_workers_give_the_same_rows_and_the_outputs_are_written(short, tmp_path):
    _meta, specs = load_test_file(short)
    cases = lhs_cases([parse_vary("payload_kg=0:0.5"), parse_vary("vbat_v=14:17")], 4, seed=2)
    jobs = sweep_jobs([("factory", None)], cases)
    out = []
    for w in (1, 2):
        with SweepRunner(workers=w) as runner:
            res = runner.run(specs, load_params(), jobs, 0)
            assert runner.n_workers == w
        out.append([{k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()
                     if k != "wall_s"} for r in res.rows])
    assert out[0] == out[1] and [r["case"] for r in out[0]] == [0, 1, 2, 3]
    summary = write_all(res.rows, specs, ["payload_kg", "vbat_v"], tmp_path)
    rows, doc = read_sweep(tmp_path)
    assert len(rows) == 4 and doc["gain_sets"]["factory"]["cases"] == 4
    assert summary["worst_metric"] in {f"{s.name}.{k}" for s in specs for k in s.limits}
    for name in ("cases.csv", "passfail.png", "worst_heatmap.png", "distributions.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_cli_robust_plain_loop(short, tmp_path):
    gains = tmp_path / "soft.toml"
    save_gain_set(gains, {GainKey.parse("POS.ROLL.P"): Gain(10.0, 0.0, 0.0)})
    assert load_gain_set(gains)
    proc = subprocess.run([sys.executable, "-m", "app", "robust", str(short), "--vary", "payload_kg=0:0.5:2",
                           "--gains", str(gains), "--workers", "0", "--out", str(tmp_path / "o"), "--json"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["cases"] == 2 and set(doc["gain_sets"]) == {"soft"}
    assert (tmp_path / "o" / "cases.parquet").is_file()
    bad = subprocess.run([sys.executable, "-m", "app", "robust", str(short), "--vary", "payload=0:1:2"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown quantity" in bad.stderr


def test_ctrl_c_keeps_the_cases_that_finished(short):
    _meta, specs = load_test_file(short)
    jobs = sweep_jobs([("a", None)], grid_cases([parse_vary("vbat_v=14:17:3")]))
    seen = []

    def progress(done, total, failures):
        seen.append((done, total, failures))
        if done == 1:
            raise KeyboardInterrupt

    with SweepRunner(workers=0) as runner:
        out = runner.run(specs, load_params(), jobs, 0, progress=progress)
    assert out.cancelled == "interrupted (Ctrl-C)" and out.total == 3
    assert [r["vbat_v"] for r in out.rows] == [14.0] and seen == [(1, 3, 0)]


def test_the_factory_gain_file_holds_the_firmwares_factory_set():
    # docs/robustness.md's measured table compares assets/gains/factory.toml with Table 3.1's set
    from plant.fw_gains import FACTORY_VEL, factory_gains, seed_hardware_gains

    root = Path(__file__).resolve().parents[3]
    factory = load_gain_set(root / "assets/gains/factory.toml")
    assert factory == factory_gains()
    assert factory[GainKey("VEL", "PITCH", "P")] == Gain(*FACTORY_VEL["pitch_pos"], 0.0)
    assert factory != seed_hardware_gains()
    robust = load_gain_set(root / "assets/gains/robust-payload.toml")  # kardan tune --robust's proposal
    assert set(robust) == set(factory) and robust[GainKey("VEL", "PITCH", "P")] == Gain(0.4, 0.05, 0.0)


@pytest.mark.parametrize("fixed_point", [False, True])
def test_the_direct_links_raw_log_gives_the_series_of_its_typed_samples(fixed_point):
    # the batch collector (raw log, rounded in one vectorised pass) against the per-sample
    # collector fed with the typed samples of the same ticks: the same floats, bit for bit
    import numpy as np

    from app.core.experiments import _Collector
    from app.core.links.direct import DirectClient, DirectCollector

    client = DirectClient(load_params(), seed=2, fixed_point=fixed_point)
    fast, slow = client.series_collector(), _Collector()
    assert isinstance(fast, DirectCollector)
    client.add_listener(fast)
    client.add_listener(slow)
    client.set_telemetry_rate(100)
    client.set_setpoint("JPOS", (0.4, -0.3, 0.9))
    client.wait_ticks(60)
    client.sim_base("PITCH", 0.2, 3.0)
    client.wait_ticks(40)
    client.device.truth_enabled = False  # ticks without truth: NaN rows in both
    client.wait_ticks(10)
    client.device.truth_enabled = True
    client.wait_ticks(10)
    for tick_from in (None, 37, client.last_tick - 15):
        a, b = fast.series(tick_from), slow.series(tick_from)
        assert len(a) == len(b) > 10
        for name in ("tick", "theta", "omega", "gyro", "att", "theta_ref", "omega_ref", "motor", "truth"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.shape == y.shape and x.dtype == y.dtype, name
            assert np.array_equal(x, y, equal_nan=True), name
            assert np.array_equal(np.signbit(x), np.signbit(y)), name  # no -0.0 where the wire gives 0
    assert np.isnan(a.truth).any() and np.isfinite(a.truth).any()
    whole = fast.series()
    assert np.ptp(whole.theta[:, 2]) > 0.3 and np.ptp(whole.gyro[:, 2]) > 0.3
    assert fast.latest() == slow.latest()
    # detached: the device stops logging; with no listener it builds no samples either
    client.remove_listener(fast)
    client.remove_listener(slow)
    n = len(client.device.telemetry_log)
    client.wait_ticks(5)
    assert len(client.device.telemetry_log) == n and not client.device.emit_samples
    client.close()


def test_the_vectorised_wire_rounding_is_the_per_sample_rounding():
    import numpy as np

    from app.core.links import direct

    rng = np.random.default_rng(1)
    pi = math.pi
    x = np.concatenate([rng.uniform(-12, 12, 4000), rng.uniform(-1e-4, 1e-4, 400),
                        [0.0, -0.0, pi, -pi, 3 * pi, -3 * pi, np.nextafter(pi, 0), np.nextafter(-pi, 0),
                         direct.ANGLE_LSB_RAD / 2, -direct.ANGLE_LSB_RAD / 2, 1e3, -1e3]])
    angles = [round(((v + pi) % (2 * pi) - pi) * direct._PER_ANGLE) * direct.ANGLE_LSB_RAD for v in x.tolist()]
    sat = direct.RATE_SAT_LSB
    rates = [(v if -sat <= (v := round(r * direct._PER_RATE)) <= sat else (sat if v > 0 else -sat))
             * direct.RATE_LSB_RAD_S for r in x.tolist()]
    for got, want in ((direct._wire_angles(x), angles), (direct._wire_rates(x), rates)):
        want = np.array(want, float)
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
    assert direct._wire_angles(np.array([pi]))[0] == pytest.approx(-pi, abs=direct.ANGLE_LSB_RAD)


def test_grid_levels_are_the_decimal_values_meant():
    assert parse_vary("payload_kg=0:0.5:6").values() == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert parse_vary("vbat_v=14:17:3").values() == [14.0, 15.5, 17.0]
    assert parse_vary("encoder_bits=10:14:3").values() == [10, 12, 14]


@pytest.mark.parametrize("workers", [0, 1])
def test_a_batch_that_fails_as_a_whole_gives_error_rows_and_the_run_goes_on(short, workers):
    # a task failing outside its cases (here the specs do not parse on the worker) keeps
    # every case of it as a row with its parameters and the error, in a loop and on Dask
    _meta, specs = load_test_file(short)

    class Broken:
        def as_dict(self):
            return {"kind": "no-such-kind", "name": "broken"}

        def device_ticks(self):
            return 100

    jobs = [CaseJob(0, "g", None, {"payload_kg": 0.1}), CaseJob(1, "g", None, {"payload_kg": 0.2})]
    with SweepRunner(workers=workers) as runner:
        out = runner.run([Broken()], load_params(), jobs, 0)
        good = runner.run(specs, load_params(), jobs[:1], 0)  # the runner is still usable
    assert [r["case"] for r in out.rows] == [0, 1] and [r["payload_kg"] for r in out.rows] == [0.1, 0.2]
    assert all(r["error"] and r["passed"] is False for r in out.rows) and len(out.failures) == 2
    assert good.rows[0]["error"] is None


def test_cli_robust_grid_needs_n_and_params_errors_name_the_file(short, tmp_path, capsys):
    from app.cli import main

    assert main(["robust", str(short), "--vary", "payload_kg=0:0.5", "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "payload_kg=0:0.5:N" in err and "--samples" in err and len(err.strip().splitlines()) == 1
    missing = tmp_path / "nope.toml"
    assert main(["robust", str(short), "--vary", "payload_kg=0:0.5:2", "--params", str(missing),
                 "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{missing}: file not found" in err and ": -:" not in err


def test_heatmap_marks_a_cell_with_a_case_that_never_settles_instead_of_colouring_it():
    from matplotlib.figure import Figure

    from app.core.robust.report import _heatmap

    rows = [{"payload_kg": 0.0, "vbat_v": 14.0, "t.settling_time_s": 0.4},
            {"payload_kg": 0.5, "vbat_v": 14.0, "t.settling_time_s": math.nan},  # never settles
            {"payload_kg": 0.5, "vbat_v": 14.0, "t.settling_time_s": 0.3},  # same cell, settles
            {"payload_kg": 0.0, "vbat_v": 17.0, "t.settling_time_s": 0.6},
            {"payload_kg": 0.5, "vbat_v": 17.0, "t.settling_time_s": 0.9}]
    fig = Figure()
    ax = fig.add_subplot()
    _heatmap(ax, fig, rows, "t.settling_time_s", "max", 1.0, ["payload_kg", "vbat_v"])
    grid = np.ma.filled(ax.images[0].get_array().astype(float), np.nan)
    assert grid[0, 0] == 0.4 and grid[1, 0] == 0.6 and grid[1, 1] == 0.9
    assert math.isnan(grid[0, 1])  # not the 0.3 of the case that did settle
    (marks,) = ax.collections
    assert marks.get_offsets().tolist() == [[1.0, 0.0]]
    assert ax.get_legend().get_texts()[0].get_text().startswith("no value")
