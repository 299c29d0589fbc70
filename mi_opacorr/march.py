r"""The ray march: one voxel step, shared by the primal render and the adjoint replay.

A camera ray is clipped to the grid box, which holds ``round(length / unit_step)`` unit
steps; unit sample ``k`` lies at ``t_enter + (k + offset) unit_step`` and its ``N`` samples
at ``+ j unit_step / N``. :func:`voxel` takes one voxel's samples, classifies and corrects
them (or, ``preintegrated``, looks each segment up in the table); :func:`contribution`
composites one of them front to back, ``I = sum_i C_i a_i prod_{j<i} (1 - a_j)``.

:func:`primal` marches with that step and early ray termination; :func:`adjoint` marches
again with the same step recomputed under AD (path replay, Vicini et al. 2021, as Mitsuba's
``prb``): voxel ``v`` composites to ``(E_v, alpha_v)`` as if in front of it were empty, the
ray to ``L = sum_v T_v E_v``, ``T_{v+1} = T_v (1 - alpha_v)``, so for any parameter

    dL = sum_v T_v dE_v - R_v d alpha_v / (1 - alpha_v),

``R_v`` the radiance behind voxel ``v`` (the primal ``L`` minus what the replay has composited
so far); the opacity AOV likewise with ``E_v = alpha_v``. Memory does not grow with the ray
length. Every choice is fixed at trace time (plain Python ``if``s and ``dr.hint(...,
mode="scalar")``). The float64 twin is :mod:`mi_opacorr.twin.march`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import drjit as dr
import mitsuba as mi

from . import corner_cache
from .classification import PreintegrationTable
from .empty_space import ROW_WORD_CELLS
from .grid import INF, Grid, box_interval


class Plan:
    """How rays are marched, fixed at load (the integrator's sampling parameters).

    A plain class, not a dataclass: Dr.Jit treats dataclasses read in a loop as loop state
    and would write their fields back."""

    def __init__(self, grid: Grid, unit_step: float, oversampling: int, sample_offset: float,
                 jitter: bool, termination_threshold: float, colored: bool,
                 correct: Callable | None, table: PreintegrationTable | None,
                 shaded: bool = False) -> None:
        self.grid = grid
        self.unit_step = unit_step
        self.oversampling = oversampling
        self.sample_offset = sample_offset
        self.jitter = jitter
        self.termination_threshold = termination_threshold
        self.colored = colored  # RGB samples (shaded, or a colour transfer function)
        self.correct = correct  # one voxel's opacities -> corrected (None: preintegrated)
        self.table = table  # preintegrated: the segment table
        # preintegrated gray: the table's emission; shaded: the back sample's colour
        self.table_emission = not shaded
        self.skip = None  # an empty_space.MacroGrid: the primal steps over empty macro cells
        # (cache key, MacroGrid) where the planner has yet to measure whether skipping pays
        self.skip_open = None
        # (lo, hi) grid box of the cells that are not empty (empty_space.visible_box): the primal
        # marches only the unit steps with a sample in it (None: the whole box)
        self.visible = None
        # a slab of a bricked render (mi_opacorr.bricks): the whole-grid z of its faces
        # (None: unbounded) and each lane's transmittance in front of it (None: 1)
        self.owned = None
        self.front = None
        # what a lookup reuses from the lane's last cell: corner_cache.CELLS or FACES (None:
        # nothing)
        self.reuse = None
        self.along = None  # the grid axis every ray runs exactly along (None: not known)
        # one sample's correction where the correction is per sample (None: per voxel)
        self.correct_sample = None
        # the primal takes a unit step's samples in a loop of their own
        # (sample_step), not unrolled (voxel_step): set by the render plan
        self.sample_loop = False
        self.sample_offsets = None  # its N offsets (sample_offsets), made before the trace
        # the unrolled step reads its samples inside a branch that a packet whose lanes all
        # skip jumps over (branched_voxel_step): set by the render plan where rays run near
        # a grid axis and the primal skips
        self.branch_skips = False
        # the skips' lookup made only from where the last non-empty cell ends, inside a
        # branch (skippable_steps): set by the render plan where rays run near a grid axis
        self.gated_skips = False
        # where the skips apply, {view class: on} (planner.view_class; None: every view):
        # a render plan along an axis or obliquely drops them where its class is off
        self.skip_in = None
        # the grid axis every ray runs exactly along, where the skips read the rows' bits
        # (row_skips; None: the cube lookup): set by the render plan
        self.skip_axis = None

    @property
    def preintegrated(self) -> bool:
        return self.table is not None

    @property
    def sub_step(self) -> float:
        return self.unit_step / self.oversampling

    @property
    def terminates(self) -> bool:
        return self.termination_threshold < 1.0


@dataclasses.dataclass
class Segment:
    """A ray in grid coordinates, clipped to the box: what both marches start from."""

    o: mi.Point3f
    d: mi.Vector3f
    t_enter: mi.Float
    n_voxels: mi.UInt32
    offset: object  # unit sample's place in its step: a float, or per ray with jitter
    t_cut: mi.Float | None = None  # the first surface: samples at t >= t_cut are dropped
    k_begin: object = 0  # the first unit step marched (a slab's first owned one)


def clip_ray(plan: Plan, sampler: mi.Sampler, ray: mi.Ray3f, active: mi.Bool,
             t_cut: mi.Float | None = None, offset: mi.Float | None = None,
             visible: bool = True) -> Segment:
    """The ray in grid coordinates, its clipped interval, its number of unit steps and the
    unit sample's offset in its step; ``t_cut`` (a surface's distance, inf where none) ends
    the march at the last unit step whose first sample lies in front of it. ``offset``: the
    jitter offsets drawn already (the tiled render draws them in Mitsuba's lane order);
    None: drawn here, or ``plan.sample_offset`` without jitter. ``visible``: march only
    the unit steps that may sample ``plan.visible`` (the primal; the replay marches all)."""
    step = plan.unit_step
    o, d = plan.grid.ray_to_grid(ray)
    t_enter, t_exit = plan.grid.box_interval(o, d)
    t_enter = dr.maximum(t_enter, 0.0)
    t_exit = dr.minimum(t_exit, ray.maxt)
    n_voxels = mi.UInt32(
        dr.select(t_exit > t_enter, dr.floor((t_exit - t_enter) / step + 0.5), 0.0)
    )
    # Position of the unit sample in its step: fixed, or per ray from the sampler.
    if offset is None:
        offset = sampler.next_1d(active) if plan.jitter else plan.sample_offset
    if plan.jitter and not plan.preintegrated:
        # every unit sample inside the box, (k + xi) step < length: then each unit step of
        # the box holds one uniformly placed sample and the estimate is unbiased
        n_voxels = mi.UInt32(dr.select(t_exit > t_enter, dr.maximum(
            dr.ceil((t_exit - t_enter) / step - offset), 0.0), 0.0))
    if plan.preintegrated:
        # Segments run between consecutive samples of the other modes' sample grid: the N
        # segments of unit step k start at its N samples (the first at the unit sample,
        # t_enter + (k + offset) unit_step) and the last ends on the next step's unit
        # sample; at N = 1 and offset 1/2 they run voxel centre to voxel centre. `offset`
        # becomes that of the segments' backs, one sub-step behind the samples.
        offset = offset + 1.0 / plan.oversampling
    if t_cut is not None:
        # unit step k has a sample in front of the surface iff t_enter + (k + offset) step
        # < t_cut; NaN (rays that miss the box) and t_cut at or before the entry give none
        ahead = (t_cut - t_enter) / step - offset
        n_voxels = mi.UInt32(dr.select(ahead > 0.0, dr.minimum(dr.ceil(ahead),
                                                               mi.Float(n_voxels)), 0.0))
    k_begin = 0
    if visible and plan.visible is not None:
        k_begin, n_voxels = visible_steps(plan.visible, o, d, t_enter, step, offset, n_voxels)
    if plan.owned is not None:
        k_begin, n_voxels = owned_steps(plan.owned, o.z, d.z, t_enter, step, offset, n_voxels)
    return Segment(o, d, t_enter, n_voxels, offset, t_cut, k_begin)


#: Unit steps marched beyond those whose span ``[k, k + 1)`` (in steps, from the unit
#: sample) meets the visible box: a step's N samples reach (N - 1) / N of a step past its
#: unit sample, and one whole step more keeps the float rounding of positions safe.
VISIBLE_MARGIN_STEPS = 1.0


def visible_steps(visible: tuple, o, d, t_enter, step: float, offset, n_voxels) -> tuple:
    """``(k_begin, k_end)``: the unit steps that may hold a sample inside the box
    ``visible`` (outside it every sample's opacity is 0 and adds exactly nothing), within
    ``[0, n_voxels)``; ``(0, 0)`` where the ray misses the box."""
    tv_enter, tv_exit = box_interval(o, d, *visible)
    first = dr.floor((tv_enter - t_enter) / step - offset) - VISIBLE_MARGIN_STEPS
    end = dr.ceil((tv_exit - t_enter) / step - offset) + VISIBLE_MARGIN_STEPS
    n = mi.Float(n_voxels)
    first, end = dr.maximum(first, 0.0), dr.minimum(end, n)
    hits = (tv_exit > tv_enter) & (end > first) & (n_voxels > 0)  # (False on NaN)
    return (mi.UInt32(dr.select(hits, first, 0.0)), mi.UInt32(dr.select(hits, end, 0.0)))


def owned_steps(owned: tuple, o_z, d_z, t_enter, step: float, offset, n_voxels) -> tuple:
    """``(k_begin, k_end)``: the unit steps whose unit sample lies in the slab ``owned``
    (whole-grid z of its faces, None where unbounded). Neighbouring slabs count the steps
    before their shared face with the same arithmetic, so the slabs partition every ray's
    steps exactly, whatever the rounding."""
    n = mi.Float(n_voxels)
    marching = n_voxels > 0  # (t_enter may be inf where the ray misses the box)

    def before(face, none_value):  # steps whose unit sample comes before the face
        if face is None:
            return none_value
        crossing = (face - o_z) / dr.select(d_z != 0.0, d_z, 1.0)
        count = dr.clip(dr.ceil((crossing - t_enter) / step - offset), 0.0, n)
        return dr.select(marching, count, 0.0)

    lo, hi = owned
    rising = (before(lo, 0.0), before(hi, n))  # d_z > 0: z grows along the ray
    falling = (before(hi, 0.0), before(lo, n))
    inside = mi.Bool(True)  # d_z = 0: the ray's z decides, and it owns all steps or none
    if lo is not None:
        inside &= o_z >= lo
    if hi is not None:
        inside &= o_z < hi
    begin = dr.select(d_z > 0.0, rising[0], dr.select(d_z < 0.0, falling[0], 0.0))
    end = dr.select(d_z > 0.0, rising[1], dr.select(d_z < 0.0, falling[1],
                                                     dr.select(inside, n, 0.0)))
    return mi.UInt32(begin), mi.UInt32(dr.maximum(end, begin))


def first_front(plan: Plan, opacity, seg: Segment, active: mi.Bool) -> mi.Float:
    """``preintegrated``: the value at the front of the ray's first segment."""
    # a ray that misses the box has t_enter = inf, and o + inf * 0 = NaN would become an
    # out-of-bounds gather index (the clip in Grid.trilinear does not catch NaN)
    first = seg.offset if plan.owned is None else seg.k_begin + seg.offset
    t_front = dr.select(active, seg.t_enter + first * plan.unit_step - plan.sub_step, 0.0)
    return opacity(seg.o + t_front * seg.d)


def voxel(plan: Plan, classify, opacity, seg: Segment, k: mi.UInt32, s_front=None
          ) -> tuple[list, object]:
    """The N samples of unit step ``k``, classified and corrected: a list of
    ``(alpha, colour, emission)`` per sample for :func:`contribution`, and the value at the
    back of the last segment (``preintegrated``; else ``s_front``). ``s_front`` None:
    recompute the front of the first segment (the adjoint does, under AD)."""
    t_unit = seg.t_enter + (mi.Float(k) + seg.offset) * plan.unit_step
    ts = [t_unit + j * plan.sub_step for j in range(plan.oversampling)]
    points = [point(plan, seg, t) for t in ts]
    voxel_classify = getattr(classify, "voxel", None)
    samples = voxel_classify(points, ts) if voxel_classify is not None else [
        classify(g, t) for g, t in zip(points, ts, strict=True)]
    if not plan.preintegrated:
        alphas = plan.correct([a for a, _ in samples])
        parts = [(a_c, color, None) for (_, color), a_c in zip(samples, alphas, strict=True)]
        return cut(parts, ts, seg.t_cut), s_front
    if s_front is None:
        t = t_unit - plan.sub_step
        s_front = opacity(point(plan, seg, t))
    parts = []
    for s_back, color in samples:
        alpha, emission = plan.table.segment(s_front, s_back)
        # gray: the table's exact emission; shaded: the back sample's colour
        parts.append((alpha, None, emission if plan.table_emission else alpha * color))
        s_front = s_back
    return cut(parts, ts, seg.t_cut), s_front


def point(plan: Plan, seg: Segment, t) -> mi.Point3f:
    """The ray's point at ``t`` in grid coordinates. Rays that run exactly along grid axis
    ``plan.along`` keep their other two coordinates (``o + t 0 = o``: the same floats), so
    the lookups' work on those is the same at every step and compiles out of the loop."""
    if plan.along is None:
        return seg.o + t * seg.d
    return mi.Point3f(*(seg.o[a] + t * seg.d[a] if a == plan.along else seg.o[a]
                        for a in range(3)))


def cut(parts: list, ts: list, t_cut) -> list:
    """A surface cuts the voxel: the samples (segments: their backs) at or behind ``t_cut``
    add nothing. The per-voxel corrections were computed from all N samples of the voxel,
    so the samples in front keep the corrected opacities they have without the surface."""
    if t_cut is None:
        return parts
    out = []
    for (alpha, color, emission), t in zip(parts, ts, strict=True):
        front = t < t_cut
        out.append((dr.select(front, alpha, 0.0), color,
                    None if emission is None else dr.select(front, emission, 0.0)))
    return out


def contribution(T, part: tuple, weight_first: bool = True):
    """What one sample adds in front of transmittance ``T``: ``(T a) C`` (the primal's order)
    or, ``weight_first`` False, ``T (a C)`` (the adjoint's, where ``T`` is the voxel's own)."""
    alpha, color, emission = part
    if emission is not None:
        return T * emission
    return (T * alpha) * color if weight_first else T * (alpha * color)


@dr.syntax
def primal(plan: Plan, classify, opacity, sampler: mi.Sampler, ray: mi.Ray3f,
           active: mi.Bool, t_cut: mi.Float | None = None,
           offset: mi.Float | None = None) -> tuple[object, mi.Float]:
    """Front-to-back compositing with early termination, in front of ``t_cut`` if given:
    ``(L, T)`` per ray (``offset``: as :func:`clip_ray`)."""
    seg = clip_ray(plan, sampler, ray, active, t_cut, offset)

    # ------------------------- Loop state ------------------------------
    L = mi.Spectrum(0.0) if plan.colored else mi.Float(0.0)  # composited intensity
    T = front_transmittance(plan, seg)          # transmittance in front of the sample
    k = mi.UInt32(seg.k_begin)                  # index of the current unit step (voxel)
    active = mi.Bool(active) & (seg.n_voxels > 0 if plan.owned is None and
                                plan.visible is None else k < seg.n_voxels)  # marching
    if dr.hint(plan.front is not None and plan.terminates, mode="scalar"):
        active &= T > 1.0 - plan.termination_threshold  # stopped in front of the slab
    s_front = mi.Float(0.0)                     # preintegrated: front of the next segment
    if dr.hint(plan.preintegrated, mode="scalar"):
        s_front = first_front(plan, opacity, seg, active)

    cache = corner_cache.empty(plan.reuse)      # reuse: the last cell each lane read
    skip_state = skip_start(plan, seg)          # what the skips' lookups keep
    while dr.hint(active, label="opacorr"):
        if dr.hint(plan.sample_loop and not hasattr(classify, "voxel"), mode="scalar"):
            L, T, cache, k, skip_state = sample_step(plan, classify, seg, k, L, T, cache,
                                                   skip_state)
        else:
            L, T, cache, k, s_front, skip_state = voxel_step(plan, classify, opacity, seg, k, L,
                                                           T, cache, s_front, skip_state)
        active &= k < seg.n_voxels
        if dr.hint(plan.terminates, mode="scalar"):
            active &= T > 1.0 - plan.termination_threshold
    return L, T


def voxel_step(plan: Plan, classify, opacity, seg: Segment, k: mi.UInt32, L, T, cache,
               s_front, skip_state) -> tuple:
    """The primal's unit step ``k``, its N samples unrolled (:func:`voxel`): ``(L, T, cache,
    k, s_front, skip_state)`` after it (``cache``: the lane's last cell, :mod:`.corner_cache`;
    ``skip_state``: :func:`skippable_steps`)."""
    if plan.branch_skips:  # not preintegrated (it never skips): s_front is not carried
        L, T, cache, k, skip_state = branched_voxel_step(plan, classify, opacity, seg, k, L, T,
                                                       cache, skip_state)
        return L, T, cache, k, s_front, skip_state
    if cache is not None:
        plan.grid.cache = cache
    parts, s_back = voxel(plan, classify, opacity, seg, k, s_front)
    if cache is not None:
        cache, plan.grid.cache = plan.grid.cache, None
    if plan.skip is not None:
        # empty-space skipping: where this unit step and the next ones lie in an empty
        # macro cell, every sample has opacity 0 and adds exactly nothing: keep L and T as
        # they are and step over all of them at once
        steps, skip_state = skippable_steps(plan, seg, k, skip_state)
        keep = steps == 0
        for part in parts:
            L = dr.select(keep, L + contribution(T, part), L)
            T = dr.select(keep, T * (1.0 - part[0]), T)
        k = k + dr.select(keep, 1, steps)
    else:
        for part in parts:
            L = L + contribution(T, part)
            T = T * (1.0 - part[0])
        k = k + 1
    return L, T, cache, k, s_back if plan.preintegrated else s_front, skip_state


@dr.syntax
def branched_voxel_step(plan: Plan, classify, opacity, seg: Segment, k: mi.UInt32, L, T,
                        cache, skip_state) -> tuple:
    """:func:`voxel_step` with its skips decided first: the N samples are read and
    composited inside a symbolic ``if`` on "this step is not skipped", which a packet whose
    lanes all skip jumps over (the unrolled body reads them in every lane and then drops
    them). The same samples where they are taken, so the same floats. Pays where a packet's
    lanes skip together, rays near a grid axis (bench_skip_branch; obliquely, where the
    lanes part, it was measured up to 7 % slower: :func:`mi_opacorr.plans.branches_skips`)."""
    steps, skip_state = skippable_steps(plan, seg, k, skip_state)
    if steps == 0:
        if dr.hint(cache is not None, mode="scalar"):
            plan.grid.cache = cache
        parts, _ = voxel(plan, classify, opacity, seg, k)
        if dr.hint(cache is not None, mode="scalar"):
            cache, plan.grid.cache = plan.grid.cache, None
        for part in parts:
            L = L + contribution(T, part)
            T = T * (1.0 - part[0])
        k = k + 1
    else:
        k = k + steps
    return L, T, cache, k, skip_state


def sample_offsets(plan: Plan) -> mi.Float:
    """The N offsets ``j sub_step`` of a unit step's samples, as the unrolled body's literals
    round them to float32: the table :func:`sample_step` gathers from (a kernel input, made
    before the trace: a frozen march, :mod:`mi_opacorr.frozen_march`, records no upload)."""
    return mi.Float([j * plan.sub_step for j in range(plan.oversampling)])


@dr.syntax
def sample_step(plan: Plan, classify, seg: Segment, k: mi.UInt32, L, T, cache,
                skip_state) -> tuple:
    """:func:`voxel_step` one sample a loop iteration (a per-sample correction,
    ``plan.correct_sample``): the same positions, classification, corrections, cut, skips
    and compositing order, so the same floats; a loop body of one sample's lookups, not N
    (shaded renders that reuse nothing: :func:`mi_opacorr.plans.takes_sample_loop`)."""
    steps = mi.UInt32(0)
    if dr.hint(plan.skip is not None, mode="scalar"):
        steps, skip_state = skippable_steps(plan, seg, k, skip_state)
    offsets = plan.sample_offsets if plan.sample_offsets is not None else sample_offsets(plan)
    t_unit = seg.t_enter + (mi.Float(k) + seg.offset) * plan.unit_step
    j = dr.select(steps == 0, mi.UInt32(0), mi.UInt32(plan.oversampling))
    while dr.hint(j < plan.oversampling, label="opacorr_samples"):
        t = t_unit + dr.gather(mi.Float, offsets, j)
        if dr.hint(cache is not None, mode="scalar"):
            plan.grid.cache = cache
        a, color = classify(point(plan, seg, t), t)
        if dr.hint(cache is not None, mode="scalar"):
            cache, plan.grid.cache = plan.grid.cache, None
        (part,) = cut([(plan.correct_sample(a), color, None)], [t], seg.t_cut)
        L += contribution(T, part)
        T *= 1.0 - part[0]
        j += 1
    return L, T, cache, k + dr.select(steps == 0, 1, steps), skip_state


#: A shadow ray's march stops where its transmittance falls to this: what it still adds
#: is below a 16-bit image's step (2^-16 = 1.5e-5 after the light's 1 / 2^-13 at most).
SHADOW_MIN_TRANSMITTANCE = 1e-4


@dr.syntax
def transmittance(plan: Plan, classify, opacity, sampler: mi.Sampler, ray: mi.Ray3f,
                  active: mi.Bool, offset: mi.Float | None = None) -> mi.Float:
    """The volume's transmittance along ``ray`` up to ``ray.maxt`` (a shadow ray): the
    primal's voxel step and corrections, opacity only (``classify`` gray), early exit at
    :data:`SHADOW_MIN_TRANSMITTANCE` whatever the render's ``termination_threshold``
    (``offset``: as :func:`clip_ray`)."""
    seg = clip_ray(plan, sampler, ray, active, offset=offset)
    T = mi.Float(1.0)
    k = mi.UInt32(seg.k_begin)
    active = mi.Bool(active) & (k < seg.n_voxels)
    s_front = mi.Float(0.0)
    if dr.hint(plan.preintegrated, mode="scalar"):
        s_front = first_front(plan, opacity, seg, active)
    skip_state = skip_start(plan, seg)
    while dr.hint(active, label="opacorr_shadow"):
        parts, s_back = voxel(plan, classify, opacity, seg, k, s_front)
        steps = mi.UInt32(0)
        if dr.hint(plan.skip is not None, mode="scalar"):
            steps, skip_state = skippable_steps(plan, seg, k, skip_state)  # empty cells: T stays
        keep = steps == 0
        for part in parts:
            T = dr.select(keep, T * (1.0 - part[0]), T)
        k += dr.select(keep, 1, steps)
        if dr.hint(plan.preintegrated, mode="scalar"):
            s_front = s_back
        active &= (k < seg.n_voxels) & (T > SHADOW_MIN_TRANSMITTANCE)
    return T


@dr.syntax
def transmittance_adjoint(plan: Plan, forward: bool, classifiers: Callable,
                          sampler: mi.Sampler, ray: mi.Ray3f, active: mi.Bool, weight=None,
                          offset: mi.Float | None = None) -> mi.Float:
    """The replay of :func:`transmittance`: each voxel recomputed under AD and its share of
    ``d ln T = sum_v d ln(1 - alpha_v)`` propagated at once (``forward``: returns
    ``d ln T`` per ray; backward: accumulates ``weight d ln T`` into the parameters, ``weight``
    the adjoint of ``ln T``, and returns 0). It stops where the primal stopped (``offset``:
    the primal's jitter offset). ``classifiers() -> (classify, opacity)`` reading attached
    values is called in the loop's body: inside a loop nested in another, the adjoints reach
    the traversed constants only through reads made there."""
    seg = clip_ray(plan, sampler, ray, active, offset=offset, visible=False)
    d_log = mi.Float(0.0)
    T = mi.Float(1.0)
    k = mi.UInt32(0)
    active = mi.Bool(active) & (k < seg.n_voxels)
    while dr.hint(active, label="opacorr_shadow_adjoint"):
        with dr.resume_grad():
            classify, opacity = classifiers()
            parts, _ = voxel(plan, classify, opacity, seg, k)
            log_t = mi.Float(0.0)
            for part in parts:
                log_t += dr.log(1.0 - part[0])
            if dr.hint(forward, mode="scalar"):
                d_log += dr.forward_to(log_t)
            else:
                dr.backward_from(weight * log_t,
                                 flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        for part in parts:
            T *= 1.0 - dr.detach(part[0])
        k += 1
        active &= (k < seg.n_voxels) & (T > SHADOW_MIN_TRANSMITTANCE)
    return d_log


def front_transmittance(plan: Plan, seg: Segment) -> mi.Float:
    """1, or a slab's per-lane transmittance in front of it (``plan.front``, one value per
    lane of the wavefront, in lane order)."""
    if plan.front is None:
        return mi.Float(1.0)
    return dr.gather(mi.Float, plan.front, dr.arange(mi.UInt32, dr.width(seg.t_enter)))


def skip_start(plan: Plan, seg: Segment):
    """The skips' loop state before the first step (:func:`skippable_steps`): None where
    the plan does not skip or looks the cube up every step; the row's first word index,
    no word yet, where the rays run exactly along ``plan.skip_axis``; else, with
    ``plan.gated_skips``, nothing known of the cells ahead (-inf)."""
    if plan.skip is None:
        return None
    if plan.skip_axis is not None:
        return (plan.skip.row_first_word(plan.skip_axis, seg.o), mi.UInt32(0),
                mi.UInt32(NO_ROW_WORD), mi.Float(-INF))
    return mi.Float(-INF) if plan.gated_skips else None


#: The row word index of no word (:func:`row_skips` reads the first one it needs).
NO_ROW_WORD = 0xFFFFFFFF
#: A cell's row word, relative to its row's first: its index shifted right by this.
ROW_WORD_SHIFT = ROW_WORD_CELLS.bit_length() - 1


@dr.syntax
def skippable_steps(plan: Plan, seg: Segment, k: mi.UInt32, skip_state) -> tuple:
    """``(steps, skip_state)``: the unit steps from ``k`` on whose samples all lie in
    empty macro cells (0: none). Looked up, by ``skip_state`` (:func:`skip_start`): every
    step in the cube of empty cells around it; in the bits of the row the ray runs exactly
    along (:func:`row_skips`); or in the cube only where the step starts at or beyond the
    ray's exit from the last cell found not empty (no step that starts inside it can skip:
    one lookup a cell, not a step, and a packet whose lanes are all inside jumps over it).
    Where a rounded exit errs, a step is looked up or marched that need not be: the same
    samples either way."""
    t_first = seg.t_enter + (mi.Float(k) + seg.offset) * plan.unit_step
    if dr.hint(skip_state is None, mode="scalar"):  # every step looked up
        t_last = t_first + (plan.oversampling - 1) * plan.sub_step
        steps, _ = plan.skip.empty_steps(seg.o, seg.d, t_first, t_last, plan.unit_step)
        return steps, None
    if dr.hint(plan.skip_axis is not None, mode="scalar"):
        return row_skips(plan, seg, t_first, skip_state)
    steps = mi.UInt32(0)
    if t_first >= skip_state:
        t_last = t_first + (plan.oversampling - 1) * plan.sub_step
        steps, skip_state = plan.skip.empty_steps(seg.o, seg.d, t_first, t_last,
                                                  plan.unit_step)
    return steps, skip_state


@dr.syntax
def row_skips(plan: Plan, seg: Segment, t_first: mi.Float, skip_state: tuple) -> tuple:
    """:func:`skippable_steps` for rays running exactly along ``plan.skip_axis``: looked up
    where the step starts at or beyond the exit from the last cell found not empty, in the
    bits of the ray's row (:meth:`~mi_opacorr.empty_space.MacroGrid.row_words`), its word
    gathered only where the ray enters the next one (32 cells: once in 128 voxels)."""
    first, word, at, until = skip_state
    steps = mi.UInt32(0)
    if t_first >= until:
        axis = plan.skip_axis
        cell = plan.skip.row_cell(axis, seg.o[axis] + t_first * seg.d[axis])
        index = first + (cell >> ROW_WORD_SHIFT)
        if index != at:
            word = dr.gather(mi.UInt32, plan.skip.row_words(axis), index)
            at = index
        t_last = t_first + (plan.oversampling - 1) * plan.sub_step
        steps, until = plan.skip.row_empty_steps(axis, word, cell, seg.o, seg.d, t_last,
                                                 plan.unit_step)
    return steps, (first, word, at, until)


@dr.syntax
def adjoint(plan: Plan, forward: bool, classify, opacity, sampler: mi.Sampler, ray: mi.Ray3f,
            L: mi.Spectrum, opacity_aov: mi.Float, δL, δA, active: mi.Bool,
            t_cut: mi.Float | None = None, behind: bool = False) -> tuple:
    """The replay: propagates each voxel's share of the derivative as it goes (``forward``:
    returns the derivatives ``(dL, dA)``; backward: accumulates ``δL``, ``δA`` into the
    parameters and returns zeros). ``classify``/``opacity`` must read attached values.
    ``L`` and ``opacity_aov`` include what lies behind the volume (the nested integrator's
    part, a constant; ``behind``: there is one): it stays in ``L_rem`` behind the last voxel,
    as it should, in colour even where the volume is gray."""
    seg = clip_ray(plan, sampler, ray, active, t_cut, visible=False)
    rgb = plan.colored or behind  # what L_rem, dL and the adjoint weights carry

    L_rem = mi.Spectrum(dr.detach(L)) if rgb else mi.Float(dr.detach(L).x)
    A_rem = mi.Float(dr.detach(opacity_aov))       # what lies behind the current voxel
    dL = mi.Spectrum(0.0) if rgb else mi.Float(0.0)
    dA = mi.Float(0.0)
    weight_L = mi.Spectrum(0.0) if forward else mi.Spectrum(δL)
    if not rgb:
        weight_L = dr.sum(weight_L)  # gray: R = G = B
    weight_A = mi.Float(0.0) if forward else mi.Float(δA)
    T = mi.Float(1.0)
    k = mi.UInt32(0)
    active = mi.Bool(active) & (seg.n_voxels > 0)

    while dr.hint(active, label="opacorr_adjoint"):
        with dr.resume_grad():
            parts, _ = voxel(plan, classify, opacity, seg, k)
            E = mi.Spectrum(0.0) if plan.colored else mi.Float(0.0)
            transparency = mi.Float(1.0)
            for part in parts:
                E += contribution(transparency, part, weight_first=False)
                transparency *= 1.0 - part[0]
        kept = dr.detach(transparency)
        L_rem -= T * dr.detach(E)
        A_rem -= T * (1.0 - kept)
        with dr.resume_grad():
            ratio = dr.select(kept > 0.0, transparency / dr.select(kept > 0.0, kept, 1.0), 0.0)
            L_voxel = T * E + L_rem * ratio
            A_voxel = T * (1.0 - transparency) + A_rem * ratio
            if dr.hint(forward, mode="scalar"):
                dL_voxel, dA_voxel = dr.forward_to(L_voxel, A_voxel)  # one traversal
                dL += dL_voxel
                dA += dA_voxel
            else:
                adjoint_L = weight_L * L_voxel
                dr.backward_from((dr.sum(adjoint_L) if rgb else adjoint_L)
                                 + weight_A * A_voxel,
                                 flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        for part in parts:  # the primal's transmittance, factor by factor
            T *= 1.0 - dr.detach(part[0])
        k += 1
        active &= k < seg.n_voxels
        if dr.hint(plan.terminates, mode="scalar"):
            active &= T > 1.0 - plan.termination_threshold
    return mi.Spectrum(dL), dA
