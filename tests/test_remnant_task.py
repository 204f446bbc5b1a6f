"""The remnant task through the kernel (issue 17): vehicles given as transfer functions,
joint gain specifications, the built-in ``remnant_rate`` / ``remnant_accel`` tasks, and the
remnant study run by the kernel (``jaxfid.studies.remnant.kernel_records``).

Each test names its independent reference: python-control transfer functions typed from
coefficients, today's remnant scan and solver (:class:`jaxfid.studies.remnant.RemnantModel`,
:func:`jaxfid.studies.remnant.solve_gains`, themselves tested against python-control in
``tests/test_remnant.py``), ``scipy.signal.welch``.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.signal

from jaxfid.studies import remnant as R
from jaxfid.task.schema import TaskError, load_task, task_from_dict

#: plant shorthand -> (built-in task, python-control coefficients typed here)
PLANTS = {"1/(0)": ("remnant_rate", ([1.0], [1.0, 0.0])), "1/(0)^2": ("remnant_accel", ([1.0], [1.0, 0.0, 0.0]))}
#: short records: 2 s settle + 3 half-overlapping segments of 1024 steps
SHORT = dict(settle=2.0, nperseg=1024, segments=3)
SEEDS = np.arange(3)
OMEGA = np.array([0.1, 0.7, 2.0, 9.0, 40.0])


def _with_vehicle(name: str, vehicle: dict) -> dict:
    raw = load_task(name).raw
    return {**raw, "vehicle": vehicle}


# -- 1. vehicles as transfer functions -------------------------------------------------------
@pytest.mark.parametrize("plant", list(PLANTS))
def test_builtin_vehicle_tf_frequency_response(plant):
    """The built-in remnant task's vehicle (``[vehicle] tf``, realised by python-control)
    has the frequency response of ``control.tf`` of the shorthand's coefficients, typed
    here, at 0.1-40 rad/s (to 1e-12 relative), with the file's signal names."""
    name, (num, den) = PLANTS[plant]
    veh = load_task(name).vehicle
    assert list(veh.input_labels) == ["delta"] and list(veh.output_labels) == ["m"]
    got = np.array([veh(1j * w)[0, 0] if veh.ninputs > 1 else complex(veh(1j * w)) for w in OMEGA])
    ref = control.tf(num, den)
    want = np.array([complex(ref(1j * w)) for w in OMEGA])
    assert np.allclose(got, want, rtol=1e-12, atol=0)


def test_mimo_vehicle_tf_frequency_response():
    """A 2 x 2 vehicle given as a table of shorthand strings (outputs x inputs, one
    ``"0"``), realised by python-control, equals ``control.tf`` of each entry's typed
    coefficients at 0.1-40 rad/s; the task around it (the remnant loop on ``m``, ``d2`` a
    second external) passes the builder's checks (its network assembles)."""
    tf = [["1/(0)", "2/(1)"], ["0", "3(2)/[0.5,2]"]]
    raw = _with_vehicle("remnant_rate", {"tf": tf, "inputs": ["delta", "d2"], "outputs": ["m", "z"],
                                         "units": {"m": "deg"}})
    f = raw["forcing"]
    raw["forcing"] = {**f, "externals": ["c", "d2"], "signals": {**f["signals"], "d2": dict(f["signals"]["c"])}}
    task = task_from_dict(raw)
    veh = task.vehicle
    assert list(veh.input_labels) == ["delta", "d2"] and list(veh.output_labels) == ["m", "z"]
    ref = [[control.tf([1.0], [1.0, 0.0]), control.tf([2.0], [1.0, 1.0])],
           [control.tf([0.0], [1.0]), control.tf([3.0, 6.0], [1.0, 2.0, 4.0])]]
    for w in OMEGA:
        H = veh(1j * w)
        for i in range(2):
            for j in range(2):
                assert abs(H[i, j] - complex(ref[i][j](1j * w))) <= 1e-12 * max(1.0, abs(H[i, j]))
    assert task.units["m"] == "deg"


def test_tf_vehicle_task_round_trips_through_toml(tmp_path):
    """A task whose vehicle is given by transfer functions (the MIMO table and the built-in
    SISO string) is written by :meth:`Task.to_toml` and read back (``tomllib``) to an equal
    task with the same realised vehicle."""
    import tomllib

    for raw in (load_task("remnant_accel").raw,
                _with_vehicle("remnant_rate", {"tf": [["1/(0)"], ["2/(1)"]], "inputs": ["delta"],
                                               "outputs": ["m", "z"]})):
        t = task_from_dict(raw)
        back = task_from_dict(tomllib.loads(t.to_toml()))
        assert back == t
        for a, b in zip((t.vehicle.A, t.vehicle.B, t.vehicle.C, t.vehicle.D),
                        (back.vehicle.A, back.vehicle.B, back.vehicle.C, back.vehicle.D)):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("vehicle, match", [
    ({"tf": "(1)(2)/(0)", "inputs": ["delta"], "outputs": ["m"]}, r"vehicle\.tf: .*improper"),
    ({"tf": [["1/(0)", "(1)^2/(2)"]], "inputs": ["delta", "d2"], "outputs": ["m"]}, r"vehicle\.tf\[0\]\[1\]: .*improper"),
    ({"tf": [["1/(0)"], ["1/(1)"]], "inputs": ["delta"], "outputs": ["m"]}, r"vehicle\.tf: expected 1 x 1"),
    ({"tf": "1/(0", "inputs": ["delta"], "outputs": ["m"]}, r"vehicle\.tf"),
    ({"tf": "1/(0)", "inputs": ["delta"], "outputs": ["m"], "A": [[0.0]]}, r"vehicle: unknown key"),
    ({"tf": "1/(0)", "inputs": ["delta"], "outputs": ["y"]}, r"sensing\.visual\.signals: 'm' is not a vehicle output"),
])
def test_vehicle_tf_bad_input_names_the_key(vehicle, match):
    """A vehicle given by transfer functions is checked like the matrix form: an improper
    entry, a table of the wrong shape, a malformed shorthand, a matrix key beside ``tf``, a
    seen signal it does not produce -- each refused naming its key path."""
    with pytest.raises(TaskError, match=match):
        task_from_dict(_with_vehicle("remnant_rate", vehicle))


# -- 2. joint gain specifications ----------------------------------------------------------
@pytest.mark.parametrize("plant", list(PLANTS))
def test_joint_gains_equal_the_remnant_solver(plant):
    """K_e and K_1 solved together by the task builder (group ``remnant``: crossover 2 rad/s
    and phase margin 40 deg of the loop broken at the cue; scipy least_squares) equal
    today's :func:`jaxfid.studies.remnant.solve_gains` (a brentq on the decoupled phase
    condition) to 1e-9 relative (measured: 2e-15)."""
    from jaxfid.task.builder import solve_gains

    name, _ = PLANTS[plant]
    new = solve_gains(load_task(name))
    old = R.solve_gains(R.RemnantTask(plant=plant))
    assert set(new) == {"pilot.K_e", "pilot.K_PF"}
    assert new["pilot.K_e"] == pytest.approx(old["K_e"], rel=1e-9)
    assert new["pilot.K_PF"] == pytest.approx(old["K_1"], rel=1e-9)


def test_joint_gains_infeasible_in_range_is_refused():
    """A group whose specifications cannot be met together inside the gains' ranges (K_e
    kept above 3, where |L(j2)| = 1 with 40 deg needs K_e = 1.24) is refused naming both
    gains' key paths, the group and its ranges."""
    from jaxfid.task.builder import solve_gains

    t = load_task("remnant_rate").with_overrides({"loops.pilot.K_e": {"solve": "crossover", "target": 2.0,
                                                  "range": [3.0, 1e3], "break": "e", "group": "remnant"}})
    with pytest.raises(TaskError, match=r"loops\.pilot\.K_e and loops\.pilot\.K_PF: no gains in their ranges .*"
                                        r"group 'remnant'"):
        solve_gains(t)


# -- 3. the kernel's records against today's scan, the PSD against scipy -------------------
@pytest.fixture(scope="module", params=list(PLANTS))
def both(request):
    """(plant, the kernel's records, today's scan's records) for SEEDS at dvar 1.0 and 0.3."""
    plant = request.param
    name, _ = PLANTS[plant]
    rec = R.kernel_records(R.remnant_configs(name, (1.0, 0.3), **SHORT), SEEDS)
    m = R.build(plant=plant, **SHORT)
    old = [m.simulate(SEEDS, dvar=dv) for dv in (1.0, 0.3)]
    return plant, rec, m, old


def test_kernel_records_equal_the_remnant_scan(both):
    """The kernel's records of the remnant task (cue channel ``e``: the displayed error and
    the cue output, from ``DiscreteSystem.Mrec``) equal today's remnant scan's
    (:meth:`RemnantModel.simulate`, the same seeds and dvar) to 1e-11 of the error's peak
    (measured: 1e-13 to 2e-13; the two discretise different realisations of the same
    loop, hence rounding-level differences), and the command is the same sum of sines."""
    plant, rec, m, old = both
    assert rec.e.shape == (2, SEEDS.size, m.task.n_steps)
    np.testing.assert_allclose(rec.command, m.command, rtol=0, atol=1e-12)
    for i, o in enumerate(old):
        e, eh = np.asarray(o.e), np.asarray(o.e_hat)
        tol = 1e-11 * np.abs(e).max()
        assert np.abs(rec.e[i] - e).max() < tol
        assert np.abs(rec.e_hat[i] - eh).max() < tol
    assert rec.alive.all()


def test_kernel_psd_matches_scipy_welch_and_the_scan(both):
    """The remnant PSD from the kernel's records (:func:`kernel_psd_db`) equals
    ``scipy.signal.welch`` (Hann, half overlap, constant detrend, one-sided, per Hz / 2 pi)
    of the same records, each seed over its mean-square displayed error, averaged, to 1e-9
    dB; and today's scan's PSD (:meth:`RemnantModel.psd_db`) to 1e-8 dB (measured: 3e-12)."""
    plant, rec, m, _ = both
    om, db = R.kernel_psd_db(rec, settle=SHORT["settle"], nperseg=SHORT["nperseg"])
    k0 = m.task.n_skip
    for i, dv in enumerate((1.0, 0.3)):
        e, ne = rec.e[i][:, k0:], rec.n_eff[i][:, k0:]
        f, P = scipy.signal.welch(ne, fs=1 / m.task.dt, nperseg=SHORT["nperseg"], axis=-1)
        ref = 10 * np.log10(np.mean(P / (2 * np.pi) / np.mean(e ** 2, axis=-1, keepdims=True), axis=0))
        np.testing.assert_allclose(om, 2 * np.pi * f, rtol=1e-14)
        assert np.abs(db[i][1:] - ref[1:]).max() < 1e-9
        _, db_old = m.psd_db(SEEDS, dvar=dv)
        assert np.abs(db[i] - db_old).max() < 1e-8


# -- 4. bad input ----------------------------------------------------------------------------
def test_remnant_study_bad_input(tmp_path, capsys):
    """``jaxfid remnant`` refuses a task without exactly one cue block (naming it) and a call
    with neither ``--task`` nor ``--plant``; before anything runs."""
    from jaxfid import cli

    cases = [(["remnant", "--task", "bo105_hover", "--dvar", "1", "--out", str(tmp_path / "a")], "5 cue blocks"),
             (["remnant", "--dvar", "1", "--out", str(tmp_path / "b")], "--task"),
             (["remnant", "--task", "remnant_rate", "--dvar", "1", "--ts", "0.0625", "--out", str(tmp_path / "c")], "ts")]
    for argv, word in cases:
        assert cli.main(argv) == 2
        assert word in capsys.readouterr().err
