"""One discrete system per configuration: fused step matrix plus nonlinear elements (SPEC 11).

The network of :func:`jaxfid.task.builder.build_network` is assembled into one LTI core whose
inputs are the outputs of the nonlinear elements -- delay lines, sample-and-holds,
noise multipliers -- plus the external commands, and whose outputs feed them.  The core
is discretised exactly for inputs held over one step (ZOH, matrix exponential).

Input vector order (fixed, shared by every configuration):
``u = [write-first delay outputs, read-first delay outputs, held values, multiplier
outputs, y_c, ydot_c, h_c]``.

* *write-first* delay lines (visual del_v on phi, y, ydot, h, hdot; motion del_m on p,
  yddot, hddot): their inputs have no feedthrough from ``u`` (vehicle state outputs), so
  this step's input is known from the state before anything else and a delay of 0 steps
  is allowed (write, then read).  Their next inputs are fused into the step matrix.
* *read-first* lines (tau0 of each axis): inputs depend on this step's cue outputs;
  delay >= 1 step (read, then write).
* holds sample the current step (k mod N == 0), evaluated in levels fixed at build time
  from the feedthrough graph (the hdot_e hold depends on the h_e hold through Yp_h = 1);
  the build checks the graph is acyclic and names the cycle if not.

Everything a configuration changes (matrices, delay lengths, dvar) is an *argument* of the
compiled rollout; the :class:`Layout` (shapes, orders) is static.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import NamedTuple

import control
import numpy as np
import scipy.linalg

from .config import CHANNELS, SimConfig, whole_steps
from .task.inverse import Commands, command_histories, design_inverse
from .task.builder import build_network, checked_gains
from .runtime import release_freed_memory
from dataclasses import replace

__all__ = ["OUT_SIGNALS", "EXT_SIGNALS", "Layout", "DiscreteSystem", "DiscreteModel", "build_discrete",
           "config_gains", "network_for", "stack_systems", "step_structure", "zoh", "commands_for", "Problem", "prepare",
           "same_layout_fields", "cue_record_signals", "core_input_order"]

#: Signals the rollout reads every step (reductions and records).
OUT_SIGNALS = ("phi_c", "hdot_c", "u_m_roll", "u_m_heave", "y", "h", "phi", "delta_A", "delta_C", "phi_e", "hdot_e")
EXT_SIGNALS = ("y_c", "ydot_c", "h_c")
WRITE_FIRST_GROUPS = ("visual", "motion")


@dataclass(frozen=True)
class Layout:
    """Static structure of a discrete system (hashable: a jit static argument)."""

    n: int
    wf_names: tuple
    rf_names: tuple
    hold_channels: tuple  # index into CHANNELS per hold
    hold_levels: tuple  # tuple of tuples of hold indices
    period: int  # steps per hold period (1 when there are no cues)
    out_signals: tuple = OUT_SIGNALS
    L_wf: int = 1
    L_rf: int = 1
    #: delay lines whose delayed values the step map reads (the others feed only the
    #: holds); None: every line (:func:`step_structure`)
    step_lines: tuple | None = None
    #: ``((signal, write-first line), ...)``: output signals equal to a line's input
    #: ``C_w x`` of the same step (:func:`step_structure`)
    out_alias: tuple = ()
    #: the external inputs (commands) in the order of the rollout's input columns
    ext_signals: tuple = EXT_SIGNALS
    #: metric axes: ``out_signals[:n_axes]`` are their commands C, the next ``n_axes``
    #: their HQSF numerators (u_m): the signals whose DFTs the rollout keeps (SPEC 8)
    n_axes: int = 2
    #: indices into ``out_signals`` of the tracked outputs (y, h: errors against the
    #: desired trajectories, moments in the reductions)
    track: tuple = (4, 5)
    #: the task's cue channels (noise channels), indexed by ``hold_channels``
    channels: tuple = CHANNELS

    @property
    def n_track(self):
        return len(self.track)

    @property
    def n_wf(self):
        return len(self.wf_names)

    @property
    def n_rf(self):
        return len(self.rf_names)

    @property
    def n_hold(self):
        return len(self.hold_channels)

    @property
    def m(self):
        return self.n_wf + self.n_rf + 2 * self.n_hold + len(self.ext_signals)

    @property
    def n_out(self):
        return len(self.out_signals)

    def u_slices(self):
        a = self.n_wf
        b = a + self.n_rf
        c = b + self.n_hold
        d = c + self.n_hold
        return slice(0, a), slice(a, b), slice(b, c), slice(c, d), slice(d, d + len(self.ext_signals))


class DiscreteSystem(NamedTuple):
    """Arrays of one (or, stacked, several) discrete systems.

    ``[x, u] @ M = [x_next, wf_in_next, rf_in, outputs]``; ``[x, u] @ Mh[l]`` are the
    inputs of the holds of level l; ``[x, u] @ Mrec`` are the record-only signals of a
    step (:func:`cue_record_signals`: each hold's input, the cued error, then each cue's
    output x_hat = x_h + F(x_h r)), read by the rollout only when asked for records.
    """

    M: np.ndarray
    Mh: tuple
    n_wf: np.ndarray  # steps per write-first line (>= 0)
    n_rf: np.ndarray  # steps per read-first line (>= 1)
    dvar: np.ndarray  # per hold
    Cw: np.ndarray | None = None  # (n_wf, n): write-first line inputs C_w x (no feedthrough)
    Mrec: np.ndarray | None = None  # (n + m, 2 n_hold): cued errors, then cue outputs
    #: (n + m, n_platform): the platform excursions ``[x, u] @ Mplat`` of a step
    #: (:mod:`jaxfid.task.platform`), read by the rollout only when asked (``KernelStatic.platform``)
    Mplat: np.ndarray | None = None


def cue_record_signals(lay: Layout) -> tuple:
    """Names of the record-only signals (the columns of ``DiscreteSystem.Mrec``): each
    hold's cued error (``phi_e``, ...), then each cue's output (``phi_e_hat``, ...)."""
    names = tuple(lay.channels[c] for c in lay.hold_channels)
    return names + tuple(s + "_hat" for s in names)


def zoh(A: np.ndarray, B: np.ndarray, dt: float):
    """Exact discretisation for inputs held over one step: expm([[A, B], [0, 0]] dt)."""
    n, m = B.shape
    Z = np.zeros((n + m, n + m))
    Z[:n, :n] = A
    Z[:n, n:] = B
    E = scipy.linalg.expm(Z * dt)
    return E[:n, :n], E[:n, n:]


def config_gains(cfg: SimConfig) -> dict:
    """The solved gains of ``cfg``'s task (its model switches and parameters applied), on
    the nominal vehicle: shared by every simulator configuration of the task."""
    return checked_gains(cfg.task_model())


def network_for(cfg: SimConfig, gains: dict | None = None):
    """The signal network of ``cfg`` (:func:`jaxfid.task.builder.build_network`)."""
    task = cfg.task_model()
    return build_network(task, motion=cfg.motion, del_m=cfg.del_m, del_v=cfg.del_v,
                         motion_overrides=dict(cfg.motion_overrides) or None,
                         gains=config_gains(cfg) if gains is None else gains)


@dataclass
class DiscreteModel:
    """A configuration's discrete system in numpy, with what stability analysis needs."""

    cfg: SimConfig
    layout: Layout
    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray  # rows: every signal of the core
    D: np.ndarray  # columns in the fixed u order
    signals: list
    wf_in_rows: list
    rf_in_rows: list
    hold_in_rows: list
    out_rows: list
    n_wf: np.ndarray
    n_rf: np.ndarray
    dvar: np.ndarray
    #: per hold, the row of its cue's output x_hat (``phi_e_hat``, ...)
    cue_out_rows: list = dataclasses.field(default_factory=list)
    #: the platform excursions (:class:`jaxfid.task.platform.PlatformQuantity`) and their
    #: rows over the states and the inputs (the fixed u order)
    platform: tuple = ()
    plat_C: np.ndarray | None = None
    plat_D: np.ndarray | None = None

    def system(self, n_pad: int | None = None, L_wf: int | None = None, L_rf: int | None = None) -> DiscreteSystem:
        """Fused arrays, states zero-padded to ``n_pad`` (padded states stay zero)."""
        lay = self.layout
        n = lay.n
        N = n if n_pad is None else n_pad
        if N < n:
            raise ValueError("n_pad smaller than the system's state count")
        m = lay.m
        Cw = self.C[self.wf_in_rows]
        Dw = self.D[self.wf_in_rows]
        if np.abs(Dw).max(initial=0) > 0:
            bad = [self.signals[r] for r, row in zip(self.wf_in_rows, Dw) if np.abs(row).max() > 0]
            raise ValueError(f"discrete: write-first delay inputs {bad} have feedthrough")
        Crf, Drf = self.C[self.rf_in_rows], self.D[self.rf_in_rows]
        Co, Do = self.C[self.out_rows], self.D[self.out_rows]
        top = np.zeros((N, N + lay.n_wf + lay.n_rf + lay.n_out))
        bot = np.zeros((m, N + lay.n_wf + lay.n_rf + lay.n_out))
        top[:n, :n] = self.Ad.T
        bot[:, :n] = self.Bd.T
        c0 = N
        top[:n, c0:c0 + lay.n_wf] = (Cw @ self.Ad).T
        bot[:, c0:c0 + lay.n_wf] = (Cw @ self.Bd).T
        c0 += lay.n_wf
        top[:n, c0:c0 + lay.n_rf] = Crf.T
        bot[:, c0:c0 + lay.n_rf] = Drf.T
        c0 += lay.n_rf
        top[:n, c0:] = Co.T
        bot[:, c0:] = Do.T
        M = np.vstack([top, bot])
        Mh = []
        for lev in lay.hold_levels:
            rows = [self.hold_in_rows[i] for i in lev]
            t = np.zeros((N, len(rows)))
            t[:n] = self.C[rows].T
            Mh.append(np.vstack([t, self.D[rows].T]))
        Cwp = np.zeros((lay.n_wf, N))
        Cwp[:, :n] = Cw
        rows = list(self.hold_in_rows) + list(self.cue_out_rows)
        if len(rows) != 2 * lay.n_hold:
            raise ValueError("discrete: the model has no cue output rows (build it with build_discrete)")
        t = np.zeros((N, len(rows)))
        t[:n] = self.C[rows].T
        Mrec = np.vstack([t, self.D[rows].T])
        npl = len(self.platform)
        Mplat = np.zeros((N + m, npl))
        if npl:
            Mplat[:n] = self.plat_C.T
            Mplat[N:] = self.plat_D.T
        return DiscreteSystem(M, tuple(Mh), self.n_wf.copy(), self.n_rf.copy(), self.dvar.copy(), Cwp, Mrec, Mplat)


def core_input_order(core, net, externals) -> tuple:
    """The ports of ``core`` (of the network ``net``) in the fixed input order (module
    docstring): ``(write-first delays, read-first delays, holds, {channel: multiplier},
    the input signals in order)``."""
    delays = [p for p in core.ports if p.kind == "delay"]
    groups = {e.name: e.group for e in net.delays}
    wf = [p for p in delays if groups[p.name] in WRITE_FIRST_GROUPS]
    rf = [p for p in delays if groups[p.name] not in WRITE_FIRST_GROUPS]
    holds = [p for p in core.ports if p.kind == "hold"]
    mults = {p.param: p for p in core.ports if p.kind == "mult"}
    order = [p.output for p in wf] + [p.output for p in rf] + [p.output for p in holds] + \
            [mults[h.param].output for h in holds] + list(externals)
    return wf, rf, holds, mults, order


def build_discrete(cfg: SimConfig, gains: dict | None = None) -> DiscreteModel:
    """The discrete system of ``cfg`` (gains default: the task's solved ones)."""
    task = cfg.task_model()
    dt = cfg.dt
    net = network_for(cfg, gains)
    ext_signals, out_signals, channels = task.externals, task.out_signals, task.cue_channels
    Fw = control.tf([cfg.w_f], [1.0, cfg.w_f])
    core = net.core(delays="port", cues="port" if cfg.cues else "off", cue_filter=Fw, zero_delays="port")
    wf, rf, holds, mults, order = core_input_order(core, net, ext_signals)
    missing = [s for s in ext_signals if s not in core.inputs]
    if missing:
        raise ValueError(f"discrete: the network has no external input {missing}")
    cols = [core.input_index(s) for s in order]
    if len(cols) != len(core.inputs):
        raise ValueError("discrete: unexpected core inputs " + str(sorted(set(core.inputs) - set(order))))
    B = core.B[:, cols]
    D = core.D[:, cols]
    Ad, Bd = zoh(core.A, B, dt)
    n_wf = np.array([whole_steps(p.name, p.param, dt) for p in wf], dtype=np.int32)
    n_rf = np.array([whole_steps(p.name, p.param, dt, minimum=1) for p in rf], dtype=np.int32)
    # hold levels from the feedthrough graph: hold i depends on hold j if D[in_i, held_j or mult_j] != 0
    nh = len(holds)
    _, _, s_held, s_mult, _ = Layout(0, tuple(p.name for p in wf), tuple(p.name for p in rf), (0,) * nh, (), 1).u_slices()
    hold_in_rows = [core.index(h.input) for h in holds]
    cue_output = {c.name: c.output for c in net.cues}
    cue_out_rows = [core.index(cue_output[h.param]) for h in holds]
    dep = np.zeros((nh, nh), bool)
    for i, r in enumerate(hold_in_rows):
        dep[i] = (np.abs(D[r, s_held]) > 0) | (np.abs(D[r, s_mult]) > 0)
    levels, placed = [], set()
    while len(placed) < nh:
        lev = [i for i in range(nh) if i not in placed and all(j in placed for j in np.nonzero(dep[i])[0])]
        if not lev:
            cyc = [holds[i].name for i in range(nh) if i not in placed]
            raise ValueError(f"discrete: feedthrough cycle among the cue holds {cyc}")
        levels.append(tuple(lev))
        placed.update(lev)
    chan = tuple(channels.index(h.param) for h in holds)
    dv = cfg.effective_dvar()
    from .task.platform import config_platform, platform_rows
    plat = config_platform(cfg)  # the platform excursions: rows of the motion filters' states (issue 16 item 2)
    pC, pD = platform_rows(task, net, core, plat)
    pD = pD[:, cols]
    layout = Layout(
        n=core.A.shape[0], wf_names=tuple(p.name for p in wf), rf_names=tuple(p.name for p in rf),
        hold_channels=chan, hold_levels=tuple(levels), period=cfg.n_hold if cfg.cues else 1,
        out_signals=tuple(out_signals), L_wf=int(n_wf.max(initial=0)) + 1, L_rf=int(n_rf.max(initial=1)),
        ext_signals=tuple(ext_signals), n_axes=len(task.metric_axes),
        track=tuple(out_signals.index(s) for s in task.tracked), channels=tuple(channels),
    )
    return DiscreteModel(
        cfg, layout, Ad, Bd, core.C, D, core.signals,
        [core.index(p.input) for p in wf], [core.index(p.input) for p in rf], hold_in_rows,
        [core.index(s) for s in out_signals], n_wf, n_rf, np.array([dv[c] for c in chan], float), cue_out_rows,
        plat, pC, pD,
    )


#: states of stacked systems are padded to a multiple of this, so that the large (26
#: states) and small (25) motion systems share one executable; padded states are zero rows
#: and columns of every block product, so a larger value costs time (8: 32 states, 7%
#: slower rollout than 26, benchmarks/README.md); the state axis is not a vector axis
STATE_ALIGN = 2


def step_structure(lay: Layout, systems) -> tuple:
    """What the step maps of every system in ``systems`` (padded to one state count)
    leave out, exactly (zeros and equalities of their matrices, checked on each one):

    * ``step_lines``: the delay lines whose delayed values enter the step map ``M`` (the
      others, such as the visual delays of the sampled cues y, ydot, h, feed only the hold
      maps ``Mh``), so that a step block need not read the others' history;
    * ``out_alias``: pairs (output signal, write-first line) whose output column of ``M``
      is the line's input ``C_w x`` exactly (no other input), so that a step block need
      not compute the signal twice (phi, y, h are the inputs of the visual delays).

    Returns ``(step_lines, out_alias)``; the rollout uses them (``jaxfid.kernel.rollout``).
    """
    nwf, nrf = lay.n_wf, lay.n_rf
    nd = nwf + nrf
    s_wf, s_rf = lay.u_slices()[:2]
    read = np.zeros(nd, bool)
    alias = None
    for sy in systems:
        M = np.asarray(sy.M)
        n = M.shape[1] - nd - lay.n_out
        cols = np.r_[0:n, n + nwf:M.shape[1]]  # not the write-first line inputs (C_w x in a step block)
        g = np.concatenate([M[n + s_wf.start:n + s_wf.stop], M[n + s_rf.start:n + s_rf.stop]], axis=0)
        read |= np.any(g[:, cols] != 0, axis=1)
        Cw = np.asarray(sy.Cw) if sy.Cw is not None else np.zeros((nwf, n))
        here = set()
        for si in range(lay.n_out):
            col = M[:, n + nd + si]
            if np.any(col[n:] != 0):
                continue
            for c in range(nwf):
                if np.any(Cw[c] != 0) and np.array_equal(col[:n], Cw[c]):
                    here.add((si, c))
                    break
        alias = here if alias is None else alias & here
    return tuple(int(i) for i in np.nonzero(read)[0]), tuple(sorted(alias or ()))


def stack_systems(models: list[DiscreteModel]):
    """Pad and stack several configurations of one layout for a vmapped rollout.

    Returns ``(layout, DiscreteSystem)`` whose arrays have a leading configuration axis.
    """
    lay0 = models[0].layout
    for md in models[1:]:
        l = md.layout
        if (l.wf_names, l.rf_names, l.hold_channels, l.hold_levels, l.period) != \
           (lay0.wf_names, lay0.rf_names, lay0.hold_channels, lay0.hold_levels, lay0.period):
            raise ValueError(f"stack_systems: configuration {md.cfg.name!r} has a different layout from {models[0].cfg.name!r}")
    # canonical sizes, so that configurations of one layout share one executable:
    # states padded to a multiple of STATE_ALIGN, ring buffers to a multiple of 32 steps
    up = lambda v, k: int(-(-v // k) * k)
    n = up(max(md.layout.n for md in models), STATE_ALIGN)
    L_wf = up(max(md.layout.L_wf for md in models), 32)
    L_rf = up(max(md.layout.L_rf for md in models), 32)
    systems = [md.system(n) for md in models]
    stacked = DiscreteSystem(
        np.stack([s.M for s in systems]),
        tuple(np.stack([s.Mh[i] for s in systems]) for i in range(len(lay0.hold_levels))),
        np.stack([s.n_wf for s in systems]), np.stack([s.n_rf for s in systems]),
        np.stack([s.dvar for s in systems]), np.stack([s.Cw for s in systems]),
        np.stack([s.Mrec for s in systems]), np.stack([s.Mplat for s in systems]),
    )
    step_lines, out_alias = step_structure(lay0, systems)
    layout = replace(lay0, n=n, L_wf=L_wf, L_rf=L_rf, step_lines=step_lines, out_alias=out_alias)
    return layout, stacked


@functools.lru_cache(maxsize=8)
def _design(task, pade_order, w_q, w_h):
    return design_inverse(task, checked_gains(task), pade_order=pade_order, w_q=w_q, w_h=w_h)


@functools.lru_cache(maxsize=8)
def _commands(key: tuple, steps: int, dt: float, lead_in: float) -> Commands:
    cmds = command_histories(steps, dt, lead_in, design=_design(*key))
    release_freed_memory()  # the whole-record filter's temporaries: not resident for the run
    return cmds


@functools.lru_cache(maxsize=8)
def _direct(task, steps: int, dt: float, lead_in: float) -> Commands:
    from .task.forcing import direct_commands
    return direct_commands(task, steps, dt, lead_in)


def commands_for(cfg: SimConfig) -> Commands:
    """The nominal commands shared by every configuration with ``cfg``'s task and model
    switches: the task's desired trajectories through the inverse dynamics (SPEC 7), or
    its externals as given (direct forcing)."""
    task = cfg.task_model()
    if task.forcing["kind"] == "direct":
        return _direct(task, cfg.steps, cfg.dt, cfg.lead_in)
    key = (task, cfg.pade_order, cfg.w_q, cfg.w_h)
    return _commands(key, cfg.steps, cfg.dt, cfg.lead_in)


def same_layout_fields(cfg: SimConfig) -> tuple:
    """What configurations run together must share (one stacked system, one set of
    commands): model switches, dt, duration, ts, cues, clip, bound."""
    return (cfg.model_key(), cfg.cues, cfg.ts, cfg.clip, cfg.bound)


def check_same_layout(configs, what: str = "configuration") -> None:
    """ValueError unless every configuration shares :func:`same_layout_fields` with the first."""
    c0 = configs[0]
    for c in configs[1:]:
        if same_layout_fields(c) != same_layout_fields(c0):
            raise ValueError(f"{what} {c.name!r} differs from {c0.name!r} in model switches, dt, duration, ts, "
                             f"cues, clip or bound; run them separately")


class Problem(NamedTuple):
    """Everything the kernel needs for configurations run together, built once
    (:func:`prepare`): plain numpy arrays, no jax."""

    configs: tuple  # SimConfig per stacked configuration
    models: tuple  # DiscreteModel per configuration
    layout: Layout  # the stacked layout
    system: DiscreteSystem  # stacked (leading configuration axis)
    commands: Commands  # shared by every configuration


def prepare(configs, *, commands: Commands | None = None) -> Problem:
    """Discretise and stack ``configs`` (which must share :func:`same_layout_fields`) and
    compute their shared commands (default :func:`commands_for` the first)."""
    configs = tuple(configs)
    c0 = configs[0]
    check_same_layout(configs)
    models = tuple(build_discrete(c) for c in configs)
    lay, sys = stack_systems(list(models))
    cmds = commands if commands is not None else commands_for(c0)
    if cmds.time.size != c0.steps:
        raise ValueError(f"commands have {cmds.time.size} steps, the configuration {c0.steps}")
    return Problem(configs, models, lay, sys, cmds)
