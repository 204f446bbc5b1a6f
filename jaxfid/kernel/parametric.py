"""One configuration's discrete system as a JAX function of its continuous simulator
parameters (issue 16 item 1: gradients of the fidelity metric).

The numpy path (:func:`jaxfid.discrete.build_discrete`, Table 3's) is untouched.  Here the
network is built once at the configuration's own parameters; then its LTI blocks are
re-assembled in ``jnp`` (:func:`jaxfid.model.network.assemble` is plain linear algebra:
this is an xp-generic copy of it) with the parameterised blocks realised from the
parameters, in the same controllable canonical form python-control gives them (so the
state dimension and, at the nominal values, the matrices are the same):

* each motion filter ``W.<axis>`` of the Table 1 form ``K(0)^n/[zeta,w]`` or ``K(0)/(w)``:
  parameters ``motion_gain_<axis>`` (K), ``motion_break_<axis>`` (w) and, second order
  only, ``motion_zeta_<axis>`` (zeta);
* every cue's noise filter ``F(s) = w_f/(s + w_f)``: parameter ``w_f`` (SPEC 6);
* the cue noise variance per cue channel, ``dvar_<channel>`` (the kernel scales the clipped
  normals by ``sqrt(dvar / kappa)``: reparametrised, SPEC 6).

The fixed wiring, the port order, the :class:`jaxfid.discrete.Layout`, the step structure
and the delay lengths are taken from the numpy build at the configuration's values; the
core is discretised with ``jax.scipy.linalg.expm`` (ZOH, as :func:`jaxfid.discrete.zoh`)
and fused as :meth:`jaxfid.discrete.DiscreteModel.system` does, so the arrays go to the
unchanged kernel (:func:`jaxfid.kernel.rollout.rollout`).  Delays are whole steps and are
not parameters here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import control
import jax
import jax.numpy as jnp
import numpy as np

from ..config import SimConfig
from ..discrete import DiscreteModel, DiscreteSystem, Layout, build_discrete, network_for, \
    core_input_order, stack_systems
from ..model.network import assemble
from ..model.notation import parse_factors

__all__ = ["ParametricSystem", "build_parametric", "motion_form", "parameter_names"]

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_FORM = re.compile(rf"\s*(?P<g>{_NUM})\s*(?P<num>[^/]*?)\s*/\s*(?:\[\s*(?P<z>{_NUM})\s*,\s*(?P<wn>{_NUM})\s*\]|"
                   rf"\(\s*(?P<w1>{_NUM})\s*\))\s*")


@dataclass(frozen=True)
class MotionForm:
    """A motion filter ``K s^n / [zeta, w]`` (``order`` 2) or ``K s^n / (w)`` (order 1)."""

    gain: float
    n: int
    order: int
    w: float
    zeta: float | None

    def realise(self, K, w, zeta=None):
        """(A, B, C, D) in jnp, the controllable canonical form of python-control/scipy
        (``tf2ss``): A companion of the monic denominator, B = e1, D = b0, C = b[1:] - D a[1:]."""
        d = self.order
        a = [1.0, 2.0 * zeta * w, w * w] if d == 2 else [1.0, w]
        b = [0.0] * (d + 1)
        b[d - self.n] = K
        Dm = b[0]
        A = jnp.zeros((d, d)).at[0].set(jnp.stack([-a[i] for i in range(1, d + 1)]))
        if d == 2:
            A = A.at[1, 0].set(1.0)
        B = jnp.zeros((d, 1)).at[0, 0].set(1.0)
        C = jnp.stack([b[i] - Dm * a[i] for i in range(1, d + 1)])[None, :]
        D = jnp.reshape(jnp.asarray(Dm, float), (1, 1))
        return A, B, C.astype(A.dtype), D


def motion_form(text: str) -> MotionForm | None:
    """The Table 1 form of a motion filter shorthand, or None (``1``, ``0``, any other form)."""
    m = _FORM.fullmatch(text)
    if m is None:
        return None
    try:
        k, num, den = parse_factors(text)
    except ValueError:
        return None
    num = np.trim_zeros(np.atleast_1d(num), "f")
    n = num.size - 1
    if n < 0 or not (num[0] == 1.0 and np.all(num[1:] == 0.0)):
        return None  # the numerator must be a pure power of s
    order = 2 if m["wn"] is not None else 1
    if n > order:
        return None
    w = float(m["wn"] if order == 2 else m["w1"])
    return MotionForm(float(m["g"]), n, order, w, float(m["z"]) if order == 2 else None)


def _motion_texts(cfg: SimConfig) -> dict:
    task = cfg.task_model()
    over = dict(cfg.motion_overrides)
    return {ch: over.get(ch, task.presets[cfg.motion][ch]) for ch in task.motion_channels} if task.motion else {}


def parameter_names(cfg: SimConfig) -> dict:
    """``{name: value}`` of every continuous simulator parameter ``cfg`` has (issue 16):
    ``motion_gain_<axis>``, ``motion_break_<axis>``, ``motion_zeta_<axis>`` of each motion
    filter of the Table 1 form, ``dvar_<channel>`` and ``w_f`` when the cues are on (dvar
    also needs ``noise``)."""
    out = {}
    for ch, text in _motion_texts(cfg).items():
        f = motion_form(text)
        if f is None:
            continue
        out[f"motion_gain_{ch}"] = f.gain
        out[f"motion_break_{ch}"] = f.w
        if f.order == 2:
            out[f"motion_zeta_{ch}"] = f.zeta
    task = cfg.task_model()
    if cfg.cues and task.cue_channels:
        if cfg.noise:
            for i, c in enumerate(task.cue_channels):
                out[f"dvar_{c}"] = float(cfg.dvar[i])
        out["w_f"] = float(cfg.w_f)
    return out


def check_parameters(cfg: SimConfig, params) -> None:
    """ValueError naming a parameter ``cfg`` does not have, and what it has."""
    have = parameter_names(cfg)
    task = cfg.task_model()
    texts = _motion_texts(cfg)
    for p in params:
        if p in have:
            continue
        m = re.fullmatch(r"motion_(gain|break|zeta)_(.+)", p)
        if m:
            ax = m[2]
            if ax not in texts:
                raise ValueError(f"{p}: the task {task.name!r} has no motion axis {ax!r}; its motion axes: "
                                 f"{tuple(texts) or 'none'}")
            f = motion_form(texts[ax])
            if f is None:
                raise ValueError(f"{p}: the {ax} filter of motion {cfg.motion!r} is {texts[ax]!r}, which has no gain, "
                                 f"break frequency or damping (the Table 1 form K(0)^n/[zeta,w] or K(0)/(w) has)")
            raise ValueError(f"{p}: the {ax} filter {texts[ax]!r} is first order: it has no damping; its parameters: "
                             f"motion_gain_{ax}, motion_break_{ax}")
        m = re.fullmatch(r"dvar_(.+)", p)
        if m:
            if m[1] not in task.cue_channels:
                raise ValueError(f"{p}: the task {task.name!r} has no cue channel {m[1]!r}; its cue channels: "
                                 f"{tuple(task.cue_channels) or 'none'}")
            raise ValueError(f"{p}: the configuration has no cue noise (cues = {cfg.cues}, noise = {cfg.noise})")
        if p == "w_f":
            raise ValueError("w_f: the configuration has no cue models (cues = false), so no noise filter")
        raise ValueError(f"{p!r}: not a continuous simulator parameter of this configuration; it has "
                         f"{sorted(have)} (and the delays del_m, del_v by one-step differences)")


def _zoh(A, B, dt: float):
    n, m = B.shape
    Z = jnp.zeros((n + m, n + m), A.dtype).at[:n, :n].set(A).at[:n, n:].set(B)
    E = jax.scipy.linalg.expm(Z * dt)
    return E[:n, :n], E[:n, n:]


def _wf_block(w):
    A = jnp.reshape(-w, (1, 1))
    return A, jnp.ones((1, 1)), jnp.reshape(w, (1, 1)), jnp.zeros((1, 1))


@dataclass(frozen=True, eq=False)
class ParametricSystem:
    """A configuration's discrete system as a function of its parameters
    (:func:`build_parametric`): ``system(theta)`` gives the stacked
    :class:`~jaxfid.discrete.DiscreteSystem` (leading configuration axis of 1) in jnp."""

    cfg: SimConfig
    model: DiscreteModel  # the numpy build at cfg's values
    layout: Layout  # the stacked layout (padded, step structure at cfg's values)
    reference: DiscreteSystem  # the numpy stacked system at cfg's values
    values: dict  # every parameter's value at cfg
    _wiring: dict

    def system(self, theta: dict) -> DiscreteSystem:
        """The fused arrays at parameters ``theta`` (``{name: value}``; missing names take
        their values at ``cfg``), differentiable in jnp."""
        th = dict(self.values)
        th.update(theta)
        wr = self._wiring
        blocks = list(wr["blocks"])  # (A, B, C, D) numpy per block
        for bi, (kind, arg) in wr["param_blocks"].items():
            if kind == "motion":
                f = arg
                ch = wr["block_names"][bi][2:]
                zeta = th.get(f"motion_zeta_{ch}", f.zeta)
                blocks[bi] = f.realise(th[f"motion_gain_{ch}"], th[f"motion_break_{ch}"], zeta)
            else:
                blocks[bi] = _wf_block(th["w_f"])
        Ac, Bc, C, D = _assemble_jnp(blocks, wr)
        cols = wr["cols"]
        B = Bc[:, cols]
        D = D[:, cols]
        Ad, Bd = _zoh(Ac, B, self.cfg.dt)
        pC, pD = _platform_jnp(blocks, wr, C, D)
        dv = wr["dvar0"]
        if wr["dvar_names"]:
            dv = jnp.stack([th[nm] if nm in th else dv[i] for i, nm in enumerate(wr["dvar_names"])])
        else:
            dv = jnp.asarray(dv)
        return _fused(self.model, self.layout.n, Ad, Bd, C, D, dv, pC, pD)


def _platform_jnp(blocks, wr, C, D):
    """The platform excursions' rows ``(C_plat, D_plat)`` over the core's states and (ordered)
    inputs, in jnp (:func:`jaxfid.task.platform.platform_rows`): order 0 the felt signal's own
    row of the assembled core; order j the motion filter's states times ``C_W A_W^-j`` of
    its (parameterised) realisation, no feedthrough; a quantity that is not available, or
    a filter without states (W = 0), a zero row."""
    spec = wr["platform"]
    n, m = C.shape[1], D.shape[1]
    rows_c, rows_d = [], []
    for kind, arg, order in spec:
        if kind == "felt":
            rows_c.append(C[arg])
            rows_d.append(D[arg])
            continue
        rc = jnp.zeros((n,), C.dtype)
        if kind == "filter":
            a, _, c, _ = blocks[arg]
            (x0, x1), _, _ = wr["offsets"][arg]
            Ai = jnp.linalg.inv(jnp.asarray(a))
            row = jnp.asarray(c, C.dtype)
            for _ in range(order):
                row = row @ Ai
            rc = rc.at[x0:x1].set(row[0])
        rows_c.append(rc)
        rows_d.append(jnp.zeros((m,), D.dtype))
    if not spec:
        return jnp.zeros((0, n)), jnp.zeros((0, m))
    return jnp.stack(rows_c), jnp.stack(rows_d)


def _assemble_jnp(blocks, wr):
    """:func:`jaxfid.model.network.assemble` in jnp over the fixed wiring ``wr``."""
    nl, n = wr["nl"], wr["n"]
    A = jnp.zeros((n, n))
    Bw = jnp.zeros((n, wr["nw"]))
    Cz = jnp.zeros((nl, n))
    Dzw = jnp.zeros((nl, wr["nw"]))
    for (xs, ws, zs), (a, b, c, d) in zip(wr["offsets"], blocks):
        if xs[1] > xs[0]:
            A = A.at[xs[0]:xs[1], xs[0]:xs[1]].set(a)
            Bw = Bw.at[xs[0]:xs[1], ws[0]:ws[1]].set(b)
            Cz = Cz.at[zs[0]:zs[1], xs[0]:xs[1]].set(c)
        Dzw = Dzw.at[zs[0]:zs[1], ws[0]:ws[1]].set(d)
    Sl, Su = wr["Sl"], wr["Su"]
    M = jnp.eye(nl) - Dzw @ Sl
    Minv = jnp.linalg.inv(M)
    Cl = Minv @ Cz
    Dl = Minv @ Dzw @ Su
    Ac = A + Bw @ Sl @ Cl
    Bc = Bw @ Su + Bw @ Sl @ Dl
    npe = Su.shape[1]
    C = jnp.concatenate([Cl, jnp.zeros((npe, n))], axis=0)
    D = jnp.concatenate([Dl, jnp.eye(npe)], axis=0)
    return Ac, Bc, C, D


def _fused(md: DiscreteModel, N: int, Ad, Bd, C, D, dvar, pC=None, pD=None) -> DiscreteSystem:
    """:meth:`jaxfid.discrete.DiscreteModel.system` (states padded to ``N``) in jnp, with a
    leading configuration axis of 1; with ``pC``, ``pD`` (:func:`_platform_jnp`) its
    platform map ``Mplat`` too (the numpy build's, as a function of the parameters)."""
    lay = md.layout
    n, m = lay.n, lay.m
    Cw = C[np.array(md.wf_in_rows, int)] if md.wf_in_rows else jnp.zeros((0, n))
    Crf, Drf = C[np.array(md.rf_in_rows, int)], D[np.array(md.rf_in_rows, int)]
    Co, Do = C[np.array(md.out_rows, int)], D[np.array(md.out_rows, int)]
    width = N + lay.n_wf + lay.n_rf + lay.n_out
    top = jnp.zeros((N, width))
    bot = jnp.zeros((m, width))
    top = top.at[:n, :n].set(Ad.T)
    bot = bot.at[:, :n].set(Bd.T)
    c0 = N
    top = top.at[:n, c0:c0 + lay.n_wf].set((Cw @ Ad).T)
    bot = bot.at[:, c0:c0 + lay.n_wf].set((Cw @ Bd).T)
    c0 += lay.n_wf
    top = top.at[:n, c0:c0 + lay.n_rf].set(Crf.T)
    bot = bot.at[:, c0:c0 + lay.n_rf].set(Drf.T)
    c0 += lay.n_rf
    top = top.at[:n, c0:].set(Co.T)
    bot = bot.at[:, c0:].set(Do.T)
    M = jnp.concatenate([top, bot], axis=0)
    Mh = []
    for lev in lay.hold_levels:
        rows = np.array([md.hold_in_rows[i] for i in lev], int)
        t = jnp.zeros((N, rows.size)).at[:n].set(C[rows].T)
        Mh.append(jnp.concatenate([t, D[rows].T], axis=0))
    Cwp = jnp.zeros((lay.n_wf, N)).at[:, :n].set(Cw)
    rows = np.array(list(md.hold_in_rows) + list(md.cue_out_rows), int)
    t = jnp.zeros((N, rows.size)).at[:n].set(C[rows].T)
    Mrec = jnp.concatenate([t, D[rows].T], axis=0)
    one = lambda a: jnp.asarray(a)[None]
    Mplat = None
    if pC is not None:
        npl = pC.shape[0]
        Mplat = jnp.zeros((N + m, npl)).at[:n].set(pC.T).at[N:].set(pD.T)
    return DiscreteSystem(one(M), tuple(one(h) for h in Mh), one(md.n_wf), one(md.n_rf), one(dvar), one(Cwp),
                          one(Mrec), None if Mplat is None else one(Mplat))


def build_parametric(cfg: SimConfig) -> ParametricSystem:
    """The :class:`ParametricSystem` of ``cfg`` (the wiring, layout and step structure of
    its numpy build; :func:`jaxfid.discrete.build_discrete`)."""
    task = cfg.task_model()
    net = network_for(cfg)
    Fw = control.tf([cfg.w_f], [1.0, cfg.w_f])
    blocks, ports = net.lti_blocks(delays="port", cues="port" if cfg.cues else "off", cue_filter=Fw,
                                   zero_delays="port")
    core = assemble(blocks, ports)
    model = build_discrete(cfg)
    layout, reference = stack_systems([model])
    # the input order of build_discrete
    wf, rf, holds, mults, order = core_input_order(core, net, task.externals)
    cols = np.array([core.input_index(s) for s in order], int)
    if not np.array_equal(core.D[:, cols], model.D):
        raise RuntimeError("parametric: the input order differs from jaxfid.discrete.build_discrete's")
    # the wiring of assemble (jaxfid.model.network.assemble)
    lti_sig = [o for b in blocks for o in b.outputs]
    port_sig = [p.output for p in ports]
    signals = core.signals
    sidx = {s: k for k, s in enumerate(signals)}
    nl = len(lti_sig)
    win, offsets, mats, names = [], [], [], []
    x0 = w0 = z0 = 0
    for b in blocks:
        s = b.sys
        A = np.asarray(s.A, float).reshape(s.nstates, s.nstates)
        Bm = np.asarray(s.B, float).reshape(s.nstates, s.ninputs)
        Cm = np.asarray(s.C, float).reshape(s.noutputs, s.nstates)
        Dm = np.asarray(s.D, float).reshape(s.noutputs, s.ninputs)
        mats.append((A, Bm, Cm, Dm))
        offsets.append(((x0, x0 + s.nstates), (w0, w0 + s.ninputs), (z0, z0 + s.noutputs)))
        x0, w0, z0 = x0 + s.nstates, w0 + s.ninputs, z0 + s.noutputs
        win += list(b.inputs)
        names.append(b.name)
    S = np.zeros((len(win), len(signals)))
    for r, s in enumerate(win):
        S[r, sidx[s]] = 1.0
    # the parameterised blocks
    values = parameter_names(cfg)
    param_blocks = {}
    texts = _motion_texts(cfg)
    for bi, nm in enumerate(names):
        if nm.startswith("W.") and nm[2:] in texts:
            f = motion_form(texts[nm[2:]])
            if f is not None:
                param_blocks[bi] = ("motion", f)
        elif cfg.cues and nm.endswith(".F") and any(nm == c.name + ".F" for c in net.cues):
            param_blocks[bi] = ("w_f", None)
    for bi, (kind, f) in param_blocks.items():  # the jnp realisation equals the nominal block
        if kind == "motion":
            got = f.realise(f.gain, f.w, f.zeta)
        else:
            got = _wf_block(jnp.asarray(float(cfg.w_f)))
        for g, ref, what in zip(got, mats[bi], "ABCD"):
            g = np.asarray(g)
            if g.shape != ref.shape or not np.allclose(g, ref, rtol=1e-12, atol=1e-14):
                raise RuntimeError(f"parametric: block {names[bi]!r}: the jnp realisation's {what} {g.tolist()} differs "
                                   f"from python-control's {ref.tolist()}")
    # the platform excursions (jaxfid.task.platform.platform_rows): where each row comes from
    plat = []
    for pq in model.platform:
        if not pq.available:
            plat.append(("zero", None, pq.order))
        elif pq.order == 0:
            felt = {mc.name: mc.felt for mc in task.motion}[pq.channel]
            plat.append(("felt", core.index(felt), 0))
        else:
            bi = names.index(f"W.{pq.channel}")
            plat.append(("filter" if mats[bi][0].shape[0] else "zero", bi, pq.order))
    chans = task.cue_channels
    dvar_names = tuple(f"dvar_{chans[c]}" for c in model.layout.hold_channels) if (cfg.cues and cfg.noise) else ()
    wiring = dict(blocks=mats, offsets=offsets, block_names=names, param_blocks=param_blocks, nl=nl, n=x0, nw=w0,
                  Sl=S[:, :nl], Su=S[:, nl:], cols=cols, dvar0=np.asarray(model.dvar, float), dvar_names=dvar_names, platform=tuple(plat))
    if plat:  # the jnp platform rows at cfg's values equal the numpy build's (jaxfid.task.platform)
        Cn = np.asarray(core.C, float)
        pC, pD = _platform_jnp(mats, wiring, jnp.asarray(Cn), jnp.asarray(np.asarray(core.D, float)[:, cols]))
        for got, ref, what in ((pC, model.plat_C, "C"), (pD, model.plat_D, "D")):
            got, ref = np.asarray(got), np.asarray(ref, float)
            if got.shape != ref.shape or not np.allclose(got, ref, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(ref).max())):
                raise RuntimeError(f"parametric: the platform rows' {what} differ from jaxfid.task.platform.platform_rows'")
    if len(port_sig) + len(core.externals) != S.shape[1] - nl:
        raise RuntimeError("parametric: unexpected signal count")
    return ParametricSystem(cfg, model, layout, reference, values, wiring)
