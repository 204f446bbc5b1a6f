"""Every built-in task against an independent python-control interconnection of its file
(issue 17, "What it must show").

The reference is built here straight from the task file (``tomllib``) with python-control
(``control.ss``, ``control.pade``, ``control.interconnect``, ``control.forced_response``);
the only jaxfid code it uses is the shorthand parser :func:`jaxfid.model.notation.parse`
(SPEC 1; tested against the paper's Tables 1-2 in ``tests/test_notation.py``).  Nothing of
``jaxfid.task`` or ``jaxfid.model.network`` builds or connects anything here.  Each block
of the file becomes a named system and ``control.interconnect`` connects them by signal
name (SPEC 4 for the structural loops):

* the vehicle: ``control.ss(A, B, C, D)`` with the file's state, input and output names,
  or, given as transfer functions (``tf``), one ``control.ss`` block per (output, input)
  entry and a static sum per output (the remnant tasks: one entry);
* each seen signal ``s``: the visual delay ``del_v`` (``s`` -> ``s_v``); each motion
  channel: the motion delay ``del_m`` (``signal`` -> ``signal_m``) and the filter W(s) of
  ``[simulator.motion.<preset>]`` (-> the felt signal); every delay a diagonally balanced
  order-12 Pade (``control.pade``) per section of at most 0.2 s (matches exp(-j w tau) to
  < 1e-12 below 30 rad/s);
* ``[blocks]``: ``sum`` a static gain row, ``tf`` / ``ss`` as given, ``delay`` a Pade,
  ``cue`` a wire (the cue models are off);
* ``[loops]``: a compensator ``gain * tf`` (``rate_form``: ``K (n0 e + n1 edot) / D(s)``
  for ``tf = (n1 s + n0) / D(s)`` on its two inputs); a structural loop ``Y_e`` (error ->
  ``ue0_<loop>``), ``tau0`` (-> ``ue_<loop>``), the junction ``u = ue - u_m - K_mdot felt``
  (-> ``u_<loop>``), ``Y_NM`` (-> ``deltaM_<loop>``), ``Y_FS`` (-> the control) and
  ``Y_PF = K_PF`` (-> ``u_m_<loop>``), with ``K_e`` times ``Y_e`` and ``K_PF`` times the
  shorthand ``Y_PF`` where the file gives them (the remnant tasks);
* the forcing's externals are the inputs.

The gains under test are jaxfid's (:func:`jaxfid.task.builder.solve_gains`), the kernel
runs are jaxfid's (:func:`jaxfid.simulate`, cues off).
"""

from __future__ import annotations

import ast
import math
import operator
import tomllib
from importlib import resources

import control
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from jaxfid.model.notation import parse

#: Pade order of every delay section, and the longest section (s)
PADE_ORDER = 12
MAX_SECTION = 0.2
#: the simulator setting with delays (s): unequal, so that a swapped visual and motion
#: delay shows; whole numbers of steps at every dt below
DEL_M, DEL_V = 0.08, 0.04
#: time steps of the convergence check (s) and the run after t = 0 (s)
DTS = (0.01, 0.005, 0.0025)
DURATION = 12.0
#: the error ratio per halving of dt that first order in dt means, and the slack allowed
FIRST_ORDER, RATIO_TOL = 2.0, 0.25


def _task_names():
    root = resources.files("jaxfid") / "data" / "tasks"
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


def _raw(name: str) -> dict:
    return tomllib.loads((resources.files("jaxfid") / "data" / "tasks" / f"{name}.toml").read_text())


def test_task_list_is_the_builtin_list():
    """The tasks tested here (every ``jaxfid/data/tasks/*.toml``) are those
    :func:`jaxfid.task.schema.builtin_tasks` lists, so a new built-in task is tested."""
    from jaxfid.task.schema import builtin_tasks

    assert sorted(builtin_tasks()) == _task_names() and _task_names()


# -- the independent interconnection ------------------------------------------------
_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
        ast.Pow: operator.pow, ast.USub: operator.neg, ast.UAdd: operator.pos}


def _num(v) -> float:
    """A TOML number or an arithmetic string such as ``"0.25/32.2"`` (as Python reads it)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)

    def ev(n):
        if isinstance(n, ast.Expression):
            return ev(n.body)
        if isinstance(n, ast.Constant) and isinstance(n.value, (int, float)):
            return n.value
        if isinstance(n, ast.BinOp):
            return _OPS[type(n.op)](ev(n.left), ev(n.right))
        if isinstance(n, ast.UnaryOp):
            return _OPS[type(n.op)](ev(n.operand))
        raise ValueError(v)
    return float(ev(ast.parse(v, mode="eval")))


def _mat(rows, shape) -> np.ndarray:
    return np.array([[_num(x) for x in r] for r in rows], float).reshape(shape)


def _pade(tau: float) -> control.StateSpace:
    """exp(-tau s): a cascade of balanced order-PADE_ORDER Pade sections (a wire at 0)."""
    if tau == 0:
        return control.ss([], [], [], [[1.0]])
    k = max(1, math.ceil(tau / MAX_SECTION - 1e-12))
    num, den = control.pade(tau / k, PADE_ORDER)
    sec = control.ss(control.tf(num, den))
    A, B, C, D = (np.asarray(m, float) for m in (sec.A, sec.B, sec.C, sec.D))
    # the companion form spans (1/tau)^n: scale the states from the bordered [[A, B], [C, 0]]
    t = scipy.linalg.matrix_balance(np.block([[A, B], [C, np.zeros((1, 1))]]), permute=False, separate=True)[1][0]
    t = t[:-1] / t[-1]
    sec = control.ss(A * t[None, :] / t[:, None], B / t[:, None], C * t[None, :], D)
    out = sec
    for _ in range(k - 1):
        out = control.series(out, sec)
    return out


def _tf_ss(text, gain: float = 1.0) -> control.StateSpace:
    return control.ss(gain * parse(str(text)))


def _gain_of(value, key: str, gains: dict) -> float:
    return float(gains[key]) if isinstance(value, dict) else _num(value)


def _loop_output(d: dict) -> str:
    return d["output"] if d["kind"] == "compensator" else d["control"]


def nested(raw: dict, loop: str) -> set:
    """The loops nested inside ``loop``: those whose command is its output, recursively."""
    loops = raw.get("loops", {})
    out, todo = set(), [loop]
    while todo:
        o = _loop_output(loops[todo.pop()])
        for n, d in loops.items():
            if n != loop and n not in out and d.get("command") == o:
                out.add(n)
                todo.append(n)
    return out


def interconnection(raw: dict, gains: dict, *, preset: str | None, del_m: float = 0.0, del_v: float = 0.0,
                    cut=(), brk: str | None = None):
    """The task's loop as one ``control.StateSpace`` (module docstring).

    ``cut``: signals whose producer's output is dropped (renamed ``<s>__cut``): their
    consumers read ``<s>`` as an input held at zero.  ``brk``: the loop is broken there:
    the producer outputs ``<s>__ret``, the consumers read the input ``<s>``, and the loop
    gain is ``L = -<s>__ret / <s>``.  Inputs: every signal no block produces; outputs:
    every produced signal.
    """
    blocks = []

    def add(sys, ins, outs):
        outs = [o + "__ret" if o == brk else (o + "__cut" if o in cut else o) for o in outs]
        A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
        n = A.shape[0]
        blocks.append(control.ss(A.reshape(n, n), B.reshape(n, len(ins)), C.reshape(len(outs), n),
                                 D.reshape(len(outs), len(ins)), inputs=list(ins), outputs=outs,
                                 name=f"blk{len(blocks)}"))

    v = raw["vehicle"]
    if "tf" in v:  # transfer functions, one per (output, input): each a block, summed per output
        rows = [[v["tf"]]] if isinstance(v["tf"], str) else v["tf"]
        for i, (o, row) in enumerate(zip(v["outputs"], rows)):
            parts = [f"{o}__from_{u}" for u in v["inputs"]]
            for u, txt, part in zip(v["inputs"], row, parts):
                add(_tf_ss(txt), [u], [part])
            add(control.ss([], [], [], [[1.0] * len(parts)]), parts, [o])
    else:
        n, m, p = len(v["states"]), len(v["inputs"]), len(v["outputs"])
        D = _mat(v["D"], (p, m)) if "D" in v else np.zeros((p, m))
        add(control.ss(_mat(v["A"], (n, n)), _mat(v["B"], (n, m)), _mat(v["C"], (p, n)), D), v["inputs"], v["outputs"])
    sen = raw.get("sensing", {})
    for s in sen.get("visual", {}).get("signals", []):
        add(_pade(del_v), [s], [s + "_v"])
    for ch, d in sen.get("motion", {}).items():
        add(_pade(del_m), [d["signal"]], [d["signal"] + "_m"])
        add(_tf_ss(raw["simulator"]["motion"][preset][ch]), [d["signal"] + "_m"], [d["felt"]])
    for name, b in raw.get("blocks", {}).items():
        k = b["kind"]
        if k == "sum":
            add(control.ss([], [], [], [[_num(g) for g in b["gains"]]]), b["inputs"], [b["output"]])
        elif k == "tf":
            add(_tf_ss(b["tf"]), [b["input"]], [b["output"]])
        elif k == "ss":
            ni, no, nx = len(b["inputs"]), len(b["outputs"]), len(b.get("A", []))
            add(control.ss(_mat(b.get("A", []), (nx, nx)), _mat(b.get("B", []), (nx, ni)),
                           _mat(b.get("C", []), (no, nx)), _mat(b["D"], (no, ni))), b["inputs"], b["outputs"])
        elif k == "delay":
            add(_pade(_num(b["tau"])), [b["input"]], [b["output"]])
        elif k == "cue":  # cues off: a wire
            add(control.ss([], [], [], [[1.0]]), [b["input"]], [b["output"]])
        else:
            raise AssertionError(f"blocks.{name}: kind {k!r} unknown to this test")
    for name, d in raw.get("loops", {}).items():
        if d["kind"] == "compensator":
            K = _gain_of(d.get("gain", 1.0), f"{name}.gain", gains)
            tf = parse(str(d.get("tf", "1")))
            if d.get("rate_form", False):
                # K (n1 s + n0) / D(s) read as K (n0 e + n1 edot) / D(s) on [e, edot]
                num = np.trim_zeros(np.atleast_1d(np.asarray(tf.num[0][0], float)), "f")
                n1, n0 = (num[0], num[1]) if num.size == 2 else (0.0, num[0])
                s1 = control.ss(control.tf([1.0], tf.den[0][0]))
                A1, B1, C1, D1 = (np.asarray(x, float) for x in (s1.A, s1.B, s1.C, s1.D))
                row = np.array([[n0, n1]])
                add(control.ss(A1, B1 @ row, K * C1, K * D1 @ row), d["inputs"], [d["output"]])
            else:
                add(control.ss(K * tf), d["inputs"], [d["output"]])
        else:  # Hess's structural model (SPEC 4)
            ue0, ue, u, dM, um = (f"{x}_{name}" for x in ("ue0", "ue", "u", "deltaM", "u_m"))
            add(_tf_ss(d["Y_e"], _gain_of(d["K_e"], f"{name}.K_e", gains) if "K_e" in d else 1.0), [d["error"]], [ue0])
            add(_pade(_num(d["tau0"])), [ue0], [ue])
            felt, kmd = d.get("felt"), _num(d.get("K_mdot", 0.0))
            if felt is None:
                add(control.ss([], [], [], [[1.0, -1.0]]), [ue, um], [u])
            else:
                add(control.ss([], [], [], [[1.0, -1.0, -kmd]]), [ue, um, felt], [u])
            add(_tf_ss(d["Y_NM"]), [u], [dM])
            add(_tf_ss(d["Y_FS"]), [dM], [d["control"]])
            add(_tf_ss(d.get("Y_PF", "1"), _gain_of(d["K_PF"], f"{name}.K_PF", gains)), [d["control"]], [um])
    produced = [o for b in blocks for o in b.output_labels]
    assert len(set(produced)) == len(produced), "a signal is produced twice"
    free = sorted({i for b in blocks for i in b.input_labels} - set(produced))
    return control.interconnect(blocks, inplist=free, outlist=produced, inputs=free, outputs=produced,
                                check_unused=False)


def freqresp(sys, omega, outputs, inputs) -> np.ndarray:
    """H(j w), shape (len(omega), len(outputs), len(inputs))."""
    A, B, C, D = (np.asarray(x, float) for x in (sys.A, sys.B, sys.C, sys.D))
    oi = [sys.output_labels.index(s) for s in outputs]
    ii = [sys.input_labels.index(s) for s in inputs]
    B, C, D = B[:, ii], C[oi], D[np.ix_(oi, ii)]
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(1j * w * eye - A, B) + D for w in np.atleast_1d(omega)])


def closed_loop_stable(sys) -> bool:
    return bool(np.all(np.linalg.eigvals(np.asarray(sys.A, float)).real < 0))


# -- 1. every solved gain meets its specification --------------------------------------
def _solved(raw: dict):
    """``(loop, gain name, spec table)`` of every ``{solve = ...}`` gain of the file."""
    for name, d in raw.get("loops", {}).items():
        for g in ("gain", "K_e", "K_PF"):
            if isinstance(d.get(g), dict):
                yield name, g, d[g]


def _loop_gain_fn(raw: dict, gains: dict, loop: str, spec: dict):
    """L(j w) of ``loop`` on the nominal simulator (no delays), broken at the spec's
    ``break`` (default: the loop's output), every loop neither it nor nested in it cut
    (outer loops open, other axes' controls held at zero)."""
    loops = raw["loops"]
    brk = spec.get("break", _loop_output(loops[loop]))
    inside = nested(raw, loop)
    cut = tuple(_loop_output(d) for n, d in loops.items() if n != loop and n not in inside)
    sys = interconnection(raw, gains, preset=raw.get("simulator", {}).get("nominal", "perfect"), cut=cut, brk=brk)
    return (lambda w: -freqresp(sys, w, [brk + "__ret"], [brk])[:, 0, 0]), sys


def _crossings(L, lo=1e-3, hi=1e3):
    # a grid offset by a quarter of its step: a target such as 1 rad/s is never a node (where
    # |L| - 1 is zero to rounding and its sign is noise)
    w = np.logspace(np.log10(lo), np.log10(hi), 4001) * 10 ** (6 / 4000 / 4)
    g = lambda x: abs(L([x])[0]) - 1.0
    f = np.array([g(x) for x in w])
    idx = np.nonzero(np.sign(f[:-1]) != np.sign(f[1:]))[0]
    return [scipy.optimize.brentq(g, w[i], w[i + 1], xtol=1e-14, rtol=1e-14) for i in idx]


def spec_value(kind: str, L) -> float:
    """The specified quantity of loop gain ``L``: the crossover |L(j w_c)| (as |L| at the
    target, checked against 1), the phase margin at the lowest 0 dB crossing (deg), or the
    closed-loop resonant peak max |L / (1 + L)| (dB, refined from a fine grid).

    No built-in task uses the last two yet; on a variant of bo105_hover (roll K_PF for a
    45 deg phase margin, heave K_PF for a 1 dB peak, solved by jaxfid) they gave residuals
    0 and 1.9e-9.  That check is not in the suite: jaxfid's solve of those two specs
    took 94 s here."""
    if kind == "phase_margin":
        wc = _crossings(L)[0]
        return 180.0 + math.degrees(np.angle(L([wc])[0]))
    if kind == "resonant_peak":
        T = lambda w: np.abs(L(w) / (1 + L(w)))
        w = np.logspace(-3, 3, 6001)
        i = int(np.argmax(T(w)))
        r = scipy.optimize.minimize_scalar(lambda lw: -T([10 ** lw])[0], bounds=(np.log10(w[max(i - 1, 0)]),
                                           np.log10(w[min(i + 1, w.size - 1)])), method="bounded",
                                           options={"xatol": 1e-12})
        return 20 * math.log10(max(-r.fun, T(w).max()))
    raise AssertionError(kind)


@pytest.mark.parametrize("name", _task_names())
def test_solved_gains_meet_their_specifications(name):
    """Every ``{solve = ...}`` gain of the task, at jaxfid's value
    (:func:`jaxfid.task.builder.solve_gains`), meets its specification to 1e-6 on the
    independent interconnection (module docstring; reference: python-control): a
    crossover |L(j w_c)| = 1, a phase margin or a resonant peak at its target, with L
    broken at the gain's ``break`` signal and the loops not nested in it open.  The
    crossover is also the lowest 0 dB crossing of L (SPEC 4), and the whole nominal loop
    is stable (Pade delays)."""
    from jaxfid.task.builder import solve_gains
    from jaxfid.task.schema import load_task

    raw = _raw(name)
    gains = solve_gains(load_task(name))
    specs = list(_solved(raw))
    assert sorted(gains) == sorted(f"{lp}.{g}" for lp, g, _ in specs)
    for loop, g, spec in specs:
        L, sys = _loop_gain_fn(raw, gains, loop, spec)
        kind, target = spec["solve"], _num(spec["target"])
        if kind == "crossover":
            assert abs(abs(L([target])[0]) - 1.0) < 1e-6, (loop, g, abs(L([target])[0]))
            assert abs(_crossings(L)[0] - target) < 1e-6 * target, (loop, g, _crossings(L))
        else:
            assert abs(spec_value(kind, L) - target) < 1e-6, (loop, g, kind, spec_value(kind, L), target)
    nominal = raw.get("simulator", {}).get("nominal", "perfect")
    assert closed_loop_stable(interconnection(raw, gains, preset=nominal))


# -- 2. the kernel against the interconnection, cues off ---------------------------------
def _settings(raw: dict, gains: dict) -> list:
    """``(motion preset, del_m, del_v)`` of the simulator settings compared: the nominal
    (flight) preset without delays, and every other motion preset with DEL_M, DEL_V
    whose whole loop is stable on the interconnection (a task without motion: DEL_V)."""
    presets = list(raw.get("simulator", {}).get("motion", {}))
    if not raw.get("sensing", {}).get("motion"):
        return [(None, 0.0, 0.0), (None, 0.0, DEL_V)]
    nominal = raw["simulator"].get("nominal", "perfect")
    out = [(nominal, 0.0, 0.0)]
    for p in presets:
        if p != nominal and closed_loop_stable(interconnection(raw, gains, preset=p, del_m=DEL_M, del_v=DEL_V)):
            out.append((p, DEL_M, DEL_V))
    return out


def _dft(x, t, omega, dt):
    """The kernel's single-frequency DFT: sum_k x_k dt exp(-j w t_k) (jaxfid.kernel.reference, step 6)."""
    return (x[None, :] * np.exp(-1j * np.outer(omega, t))).sum(axis=1) * dt


def kernel_errors(name: str, dt: float, seeds=(0, 1)) -> dict:
    """Largest differences between the kernel (cues off) and the interconnection driven
    by the kernel's own command histories (``control.forced_response``, inputs linear
    between samples), per (setting, metric axis): ``'u'`` of the numerator's record,
    ``'c'`` of the command's, relative to the interconnection's largest |value|; ``'U'``
    of the numerator's DFT on the metric grid, relative to its largest |value|."""
    import jaxfid
    from jaxfid.task.builder import solve_gains
    from jaxfid.task.schema import load_task

    raw = _raw(name)
    gains = solve_gains(load_task(name))
    settings = _settings(raw, gains)
    axes = list(raw["metric"]["axes"].items())
    cfgs = [jaxfid.SimConfig(name=f"s{i}", task=name, **({"motion": p} if p else {}), del_m=dm, del_v=dv, dt=dt,
                             duration=DURATION, cues=False) for i, (p, dm, dv) in enumerate(settings)]
    res = jaxfid.simulate(cfgs, np.asarray(seeds), records=True)
    cmds = res.commands
    t = np.asarray(cmds.time)
    ext = np.asarray(cmds.as_inputs())
    assert list(cmds.names) == list(raw["forcing"]["externals"])
    out = {}
    for i, (p, dm, dv) in enumerate(settings):
        sys = interconnection(raw, gains, preset=p, del_m=dm, del_v=dv)
        assert sorted(sys.input_labels) == sorted(cmds.names), sys.input_labels  # the loop is closed
        sigs = [a["numerator"] for _, a in axes] + [a["command"] for _, a in axes]
        sub = control.ss(sys.A, sys.B[:, [sys.input_labels.index(s) for s in cmds.names]],
                         sys.C[[sys.output_labels.index(s) for s in sigs]],
                         sys.D[np.ix_([sys.output_labels.index(s) for s in sigs],
                                      [sys.input_labels.index(s) for s in cmds.names])])
        ref = np.atleast_2d(np.asarray(control.forced_response(sub, t - t[0], ext.T).outputs, float))
        # the records are compared from 2 s after the start on: a forcing that starts with a
        # jump (a sum-of-sines at t = -lead_in) passes a step through the pilot's delays, on
        # which the reference's Pade stand-ins ring by a few percent whatever dt is (the
        # kernel's delays are exact); the DFTs (whole record) are not affected measurably
        k0 = int(np.searchsorted(t, t[0] + 2.0))
        for j, (an, a) in enumerate(axes):
            rec_u, rec_c = res.records[a["numerator"]][i], res.records[a["command"]][i]
            assert np.array_equal(rec_u[0], rec_u[-1])  # cues off: no noise, every seed alike
            u_ref, c_ref = ref[j], ref[len(axes) + j]
            U_ref = _dft(u_ref, t, res.omega, dt)
            out[(p, dm, dv, an)] = {
                "u": float(np.abs(rec_u[0][k0:] - u_ref[k0:]).max() / np.abs(u_ref[k0:]).max()),
                "c": float(np.abs(rec_c[0][k0:] - c_ref[k0:]).max() / np.abs(c_ref[k0:]).max()),
                "U": float(np.abs(res.U[i, 0, j] - U_ref).max() / np.abs(U_ref).max()),
            }
    return out


@pytest.mark.parametrize("name", _task_names())
def test_kernel_converges_to_the_interconnection_at_first_order(name):
    """With the cue models off, the kernel (:func:`jaxfid.simulate`, records, 2 seeds,
    12 s after t = 0) agrees with the independent interconnection (module docstring;
    reference: python-control's ``forced_response`` on the kernel's own command
    histories ``result.commands``, every external an input, so every cross-axis path is
    in) for U (each metric axis' numerator record and its DFT on the metric grid) and C
    (its command record), on the nominal simulator and on every other motion preset with
    del_m = 0.08 s, del_v = 0.04 s whose loop is stable, with an error that halves with
    dt (SPEC 11: first order in dt).  Measured (bo105_hover, largest relative error over
    the four settings perfect/large/small/static; ratio = e(dt) / e(dt/2)):

    ========  ==========  ==========  ===========  ===========  ============
    quantity  axis        dt = 0.01   dt = 0.005   dt = 0.0025  ratios
    ========  ==========  ==========  ===========  ===========  ============
    u_m rec   roll        4.4e-2      2.1e-2       9.9e-3       2.01-2.14, 2.01-2.07
    u_m rec   heave       2.6e-3      1.3e-3       6.4e-4       2.00-2.03, 2.00-2.01
    u_m DFT   roll        6.4e-2      3.1e-2       1.5e-2       2.02-2.09, 2.01-2.04
    u_m DFT   heave       1.3e-3      6.4e-4       3.2e-4       2.01-2.04, 2.00-2.02
    c rec     roll/heave  9.3e-3      4.4e-3       2.1e-3       2.00-2.12, 2.00-2.06
    ========  ==========  ==========  ===========  ===========  ============

    (the same from 2 s on; nieuwenhuizen2008_ks2, forcing up to 16.3 rad/s: u_p record
    0.102 / 0.051 / 0.025 and its DFT 0.084 / 0.042 / 0.021 with one-to-one motion;
    remnant_rate, delta record 8.7e-3 / 4.3e-3 / 2.2e-3 (ratios 2.01, 2.01), its DFT
    1.0e-2 / 5.1e-3 / 2.5e-3; remnant_accel 2.5e-2 / 1.3e-2 / 6.3e-3 (1.99, 2.00) and
    2.1e-2 / 1.1e-2 / 5.3e-3 (1.97, 1.99), without del_v; with del_v = 0.04 s alike)

    A dt-independent difference (a wrong gain, delay or connection) would leave an error
    floor and the ratio would fall towards 1.
    """
    errs = {dt: kernel_errors(name, dt) for dt in DTS}
    keys = list(errs[DTS[0]])
    assert keys and all(list(errs[dt]) == keys for dt in DTS)
    lines, bad = [], []
    for k in keys:
        for q in ("u", "c", "U"):
            e = [errs[dt][k][q] for dt in DTS]
            r = [a / b for a, b in zip(e[:-1], e[1:])]
            lines.append(f"{k} {q}: " + " ".join(f"{x:.3e}" for x in e) + " ratios " + " ".join(f"{x:.3f}" for x in r))
            if not all(abs(x - FIRST_ORDER) < RATIO_TOL for x in r) or e[-1] > 0.05:
                bad.append(lines[-1])
    assert not bad, "\n".join(["not first order in dt:"] + bad + ["all:"] + lines)
