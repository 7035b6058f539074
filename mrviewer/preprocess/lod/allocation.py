"""Levels per block under a voxel budget: minimise the summed cost (issue 13, point 4).

Owns the allocation (:func:`allocate`, its :class:`AllocationInfo` report and the hull steps); it knows
costs and voxels, not what the costs measure. No state.

Given a cost table ``cost[b, l]`` (the image error of block ``b`` at level ``l``, e.g. the
visibility-weighted TF-space distortion ``W[b] * D[b, l]``; Ljung et al. 2004) and the voxels
of level ``l``, ``(block_size >> l)^3``, choose one level per visible block that minimises
``sum_b cost[b, l_b]`` subject to ``sum_b voxels(l_b) <= budget`` and to the packed atlas
(:func:`mrviewer.preprocess.atlas_format.atlas_dims`) fitting the budget and the GPU's 3-D texture limit.

This is a multiple-choice knapsack. The method is the Lagrangian one of Shoham & Gersho (1988)
with the greedy completion of the LP relaxation (Sinha & Zoltners 1979):

1. Per block, the lower convex hull of its points ``(voxels(l), cost[b, l])``, walked from the
   coarsest allowed level towards finer ones (each step the largest cost decrease per added
   voxel). Points above the hull, or finer and no cheaper than the hull's end, are never chosen.
2. Every hull step has a gain per voxel; along one block's hull the gains decrease. Taking all
   steps of gain > lambda is the per-block ``argmin_l cost[b, l] + lambda * voxels(l)``
   (Shoham & Gersho's Lagrangian solution), and by Everett's theorem it is optimal among *all*
   choices with at most its voxels. Instead of bisecting lambda, the steps of all blocks are
   sorted by gain once; the longest prefix that fits the budget is the Lagrangian solution for
   the critical multiplier, found exactly (a bisection over lambda converges to the same
   breakpoint), and the sort is reused by steps 3 and 4.
3. The left-over budget goes to the remaining steps, best gain per voxel first, skipping those
   that no longer fit (and the later steps of their blocks): vectorized in rounds, each round
   takes the prefix that fits and drops every step larger than what is left, so there are at
   most as many rounds as distinct step sizes (<= n_levels (n_levels - 1) / 2).
4. The atlas rounds the packed voxels up to whole slots on a near-cubic grid; where the atlas
   overshoots the budget the voxel target is lowered and steps 2-3 rerun on the same sort (as
   :func:`mrviewer.preprocess.lod.thesis.select_lod` does).

Quality bound: the LP relaxation (the prefix plus the fitting fraction of the first step that
did not fit) is a lower bound on the true optimum, so the result is within the cost decrease
of that one hull step of the optimum (``AllocationInfo.lower_bound`` certifies it).

Tie rule: a finer level with *equal* cost is a hull step of gain 0. Such steps sort after every
step of positive gain, so when the budget is short blocks stay at the coarser of equal-cost
levels, and the budget left after all positive-gain steps refines them (in block order). A
budget large enough for every visible block at its finest minimum-cost level (level 0, where
``cost[b, 0] = 0 <= cost[b, l]``) gives every visible block that level. Among equal gains per
voxel, lower block indices go first (the sort is stable).

References
----------
Y. Shoham and A. Gersho, "Efficient bit allocation for an arbitrary set of quantizers",
IEEE Trans. Acoustics, Speech, and Signal Processing 36(9), 1445-1453, 1988.
H. Everett, "Generalized Lagrange multiplier method for solving problems of optimum allocation
of resources", Operations Research 11(3), 399-417, 1963.
P. Sinha and A. A. Zoltners, "The multiple-choice knapsack problem", Operations Research 27(3),
503-515, 1979.
P. Ljung, C. Lundstrom, A. Ynnerman and K. Museth, "Transfer function based adaptive
decompression for volume rendering of large medical data sets", IEEE Symposium on Volume
Visualization and Graphics 2004, 25-32.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ...modes import LodStrategy
from ..atlas_format import atlas_dims
from .report import INVISIBLE, LodReport, level_voxels

__all__ = ["AllocationInfo", "HullSteps", "allocate", "allocation_report", "hull_steps",
           "lagrangian_levels"]


@dataclass
class AllocationInfo:
    """What :func:`allocate` found besides the levels.

    Attributes
    ----------
    lam : float
        The critical Lagrange multiplier (cost per voxel): the gain per voxel of the first hull
        step that did not fit the (final) voxel target; 0 when every step fitted, inf when
        not even the coarsest levels fit. Every hull step of larger gain is taken.
    packed_voxels : int
        Voxels of the chosen levels (invisible blocks take none).
    target_voxels : int
        The voxel budget the allocation ran under (the budget, lowered where the atlas's
        rounding overshot it).
    atlas_shape : tuple of int or None
        ``atlas_dims(packed_voxels, block_size, max_texture)``; None without ``max_texture``.
    atlas_voxels : int
        Texels of that atlas (``packed_voxels`` without ``max_texture``).
    cost : float
        ``sum_b cost[b, l_b]`` over the visible blocks.
    lagrangian_cost : float
        The cost of the Lagrangian solution (the sorted prefix) before the greedy completion.
    lower_bound : float
        The LP-relaxation optimum for ``target_voxels``: no choice of levels within that
        budget costs less, so ``cost - lower_bound`` bounds the gap to the optimum.
    rounds : int
        Greedy completion rounds in the last run.
    warnings : list of str
    """

    lam: float
    packed_voxels: int
    target_voxels: int
    atlas_shape: tuple[int, int, int] | None
    atlas_voxels: int
    cost: float
    lagrangian_cost: float
    lower_bound: float
    rounds: int
    warnings: list[str] = field(default_factory=list)


@dataclass
class HullSteps:
    """Per block, the steps along the lower convex hull of ``(voxels(l), cost[b, l])``.

    Step ``k`` of block ``b`` goes from level ``src[b, k]`` to the finer ``dst[b, k]``, adds
    ``dv[b, k]`` voxels and lowers the cost by ``dc[b, k] >= 0``; ``valid[b, k]`` marks real
    steps (a block's steps are ``k = 0 .. n_b - 1``). ``start`` is each block's coarsest
    allowed level (the hull's first point).
    """

    start: np.ndarray   # (n_blocks,) int64
    src: np.ndarray     # (n_blocks, n_levels - 1) int64
    dst: np.ndarray     # (n_blocks, n_levels - 1) int64
    dv: np.ndarray      # (n_blocks, n_levels - 1) int64
    dc: np.ndarray      # (n_blocks, n_levels - 1) float64
    valid: np.ndarray   # (n_blocks, n_levels - 1) bool


def _level_bounds(bound, default: int, n_blocks: int, n_levels: int, name: str) -> np.ndarray:
    if bound is None:
        return np.full(n_blocks, default, dtype=np.int64)
    arr = np.broadcast_to(np.asarray(bound, dtype=np.int64), (n_blocks,)).copy()
    if arr.size and (arr.min() < 0 or arr.max() >= n_levels):
        raise ValueError(f"{name} must be in 0..{n_levels - 1}")
    return arr


def _check_inputs(cost, visible, block_size, min_level, max_level):
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2 or cost.shape[1] < 1:
        raise ValueError(f"cost must be (n_blocks, n_levels), got shape {cost.shape}")
    n_blocks, n_levels = cost.shape
    bs = int(block_size)
    if bs < 1 or bs & (bs - 1) or bs >> (n_levels - 1) < 1:
        raise ValueError(f"block_size {bs} must be a power of two with {n_levels} levels (>= 2^{n_levels - 1})")
    visible = np.asarray(visible, dtype=bool).ravel()
    if visible.shape != (n_blocks,):
        raise ValueError(f"visible must have {n_blocks} entries, got {visible.size}")
    lo = _level_bounds(min_level, 0, n_blocks, n_levels, "min_level")
    hi = _level_bounds(max_level, n_levels - 1, n_blocks, n_levels, "max_level")
    if np.any(lo > hi):
        raise ValueError("min_level must not exceed max_level")
    lv = np.arange(n_levels)
    allowed = (lv[None, :] >= lo[:, None]) & (lv[None, :] <= hi[:, None]) & visible[:, None]
    if not np.all(np.isfinite(cost[allowed])):
        raise ValueError("cost must be finite at the allowed levels of visible blocks")
    return cost, visible, bs, lo, hi, allowed


def _level_voxel_table(block_size: int, n_levels: int) -> np.ndarray:
    return (np.int64(block_size) >> np.arange(n_levels, dtype=np.int64)) ** 3


def hull_steps(cost, block_size: int, *, allowed=None, min_level=None, max_level=None) -> HullSteps:
    """The lower-convex-hull steps of every block's ``(voxels(l), cost[b, l])`` points.

    Level ``j`` is on a block's hull iff it is an ``argmin_l cost[b, l] + lam * voxels(l)`` for
    some ``lam >= 0``, i.e. iff ``max(0, max_k s(j, k)) <= min_i s(i, j)`` over the allowed
    coarser levels ``i`` and finer levels ``k``, where ``s(i, j)`` is the cost decrease per
    added voxel from ``i`` to the finer ``j``. So collinear points stay on the hull as separate,
    smaller steps, points above the hull are dropped, and so are finer levels that cost more
    than a coarser one; a finer level of *equal* cost at the hull's end is a step of gain 0 (the
    tie rule, module docstring). The coarsest allowed level always starts the hull. Vectorized
    over blocks: a loop over the level pairs only.

    Parameters
    ----------
    cost : ndarray (n_blocks, n_levels)
    block_size : int
    allowed : ndarray (n_blocks, n_levels) bool, optional
        Levels a block may take (default: ``min_level <= l <= max_level``). Blocks with none
        allowed get no steps.
    min_level, max_level : int or ndarray (n_blocks,), optional

    Returns
    -------
    HullSteps

    References
    ----------
    Shoham & Gersho (1988), section III: only the points on the lower convex hull of a
    quantizer's (rate, distortion) curve are Lagrangian solutions.
    """
    cost = np.asarray(cost, dtype=np.float64)
    n_blocks, n_levels = cost.shape
    vox = _level_voxel_table(block_size, n_levels)
    lv = np.arange(n_levels)
    if allowed is None:
        lo = _level_bounds(min_level, 0, n_blocks, n_levels, "min_level")
        hi = _level_bounds(max_level, n_levels - 1, n_blocks, n_levels, "max_level")
        allowed = (lv[None, :] >= lo[:, None]) & (lv[None, :] <= hi[:, None])
    allowed = np.asarray(allowed, dtype=bool)
    has_any = allowed.any(axis=1)
    # coarsest allowed level: the last True along l
    start = np.where(has_any, n_levels - 1 - np.argmax(allowed[:, ::-1], axis=1), 0).astype(np.int64)
    # Blocks with all levels allowed or none (the usual case: visible or not) need no masks per
    # pair; the values at levels not allowed are never read.
    all_allowed = bool((allowed == has_any[:, None]).all())
    if not allowed.all():
        cost = np.where(allowed, cost, 0.0)
    cols = [np.ascontiguousarray(cost[:, l]) for l in lv]
    lo_slope = [np.full(n_blocks, np.inf) for _ in lv]    # min over coarser i of s(i, j)
    hi_slope = [np.zeros(n_blocks) for _ in lv]           # max(0, max over finer k of s(j, k))
    for i in range(n_levels):
        for j in range(i):                                # j finer than i
            s_ij = (cols[i] - cols[j]) * (1.0 / float(vox[j] - vox[i]))
            if all_allowed:
                np.minimum(lo_slope[j], s_ij, out=lo_slope[j])
                np.maximum(hi_slope[i], s_ij, out=hi_slope[i])
            else:
                both = allowed[:, i] & allowed[:, j]
                np.minimum(lo_slope[j], np.where(both, s_ij, np.inf), out=lo_slope[j])
                np.maximum(hi_slope[i], np.where(both, s_ij, -np.inf), out=hi_slope[i])
    # Walk the members coarse to fine: nxt[l] = the next member finer than l (-1: none).
    safe = cols
    nxt = [np.full(n_blocks, -1, np.int64)]
    for l in range(1, n_levels):
        is_member = (hi_slope[l - 1] <= lo_slope[l - 1]) & allowed[:, l - 1]
        nxt.append(np.where(is_member, l - 1, nxt[l - 1]))
    n_steps = n_levels - 1
    src = np.empty((n_blocks, n_steps), np.int64)
    dst = np.empty((n_blocks, n_steps), np.int64)
    dv = np.zeros((n_blocks, n_steps), np.int64)
    dc = np.zeros((n_blocks, n_steps), np.float64)
    cur = start
    cur_cost = np.choose(cur, safe)
    for k in range(n_steps):
        n = np.choose(cur, nxt)
        ok = (n >= 0) & has_any
        new = np.where(ok, n, cur)
        new_cost = np.choose(new, safe)
        src[:, k] = cur
        dst[:, k] = new
        dv[:, k] = vox[new] - vox[cur]
        dc[:, k] = np.where(ok, np.maximum(cur_cost - new_cost, 0.0), 0.0)
        cur, cur_cost = new, new_cost
    valid = dst != src
    return HullSteps(start=start, src=src, dst=dst, dv=dv, dc=dc, valid=valid)


def lagrangian_levels(cost, lam: float, block_size: int, visible=None, *, min_level=None,
                      max_level=None) -> np.ndarray:
    """Per block ``argmin_l cost[b, l] + lam * voxels(l)`` over its allowed levels.

    The Lagrangian solution of Shoham & Gersho (1988) for multiplier ``lam`` (cost per voxel);
    exact ties go to the coarser level. By Everett's theorem it is optimal among all choices
    with at most its voxels. Invisible blocks get ``INVISIBLE``.

    Parameters
    ----------
    cost : ndarray (n_blocks, n_levels)
    lam : float
    block_size : int
    visible : ndarray (n_blocks,) bool, optional (default all visible)
    min_level, max_level : int or ndarray (n_blocks,), optional

    Returns
    -------
    ndarray (n_blocks,) int8
    """
    cost = np.asarray(cost, dtype=np.float64)
    vis = np.ones(cost.shape[0], bool) if visible is None else visible
    cost, vis, bs, _, _, allowed = _check_inputs(cost, vis, block_size, min_level, max_level)
    vox = _level_voxel_table(bs, cost.shape[1]).astype(np.float64)
    total = np.where(allowed, cost + float(lam) * vox[None, :], np.inf)
    lv = cost.shape[1] - 1 - np.argmin(total[:, ::-1], axis=1)    # ties: the coarser level
    return np.where(vis, lv, INVISIBLE).astype(np.int8)


class _Greedy:
    """The global gain-per-voxel order of all hull steps, reused for several voxel targets."""

    def __init__(self, steps: HullSteps):
        self.steps = steps
        dv = steps.dv.astype(np.float64)
        gain = np.where(steps.valid, steps.dc / np.where(steps.valid, dv, 1.0), 0.0)
        # Along a block's hull the gains decrease; rounding can break that by an ulp. The running
        # minimum keeps each block's steps in order in the global sort (no effect on exact hulls).
        gain = np.minimum.accumulate(np.where(steps.valid, gain, np.inf), axis=1)
        flat = np.flatnonzero(steps.valid.ravel())                  # block-major, k ascending
        g = -gain.ravel()[flat]
        # A stable sort by gain (equal gains: block-major, k ascending, which keeps a block's
        # steps in order) from two unstable sorts, faster than numpy's stable float sort:
        # rank the gains, then sort the unique keys rank * m + position.
        o1 = np.argsort(g)
        gs = g[o1]
        rank = np.empty(g.size, np.int64)
        if g.size:
            rank[o1] = np.concatenate(([0], np.cumsum(gs[1:] != gs[:-1])))
        order = flat[np.argsort(rank * np.int64(g.size) + np.arange(g.size))]
        n_k = steps.dv.shape[1]
        self.blk = order // n_k
        self.k = order % n_k
        self.dv = steps.dv.ravel()[order]
        self.dc = steps.dc.ravel()[order]
        self.gain = gain.ravel()[order]

    def run(self, room: int):
        """Take steps for ``room`` voxels above the coarsest levels.

        Returns (number of steps taken per block, lam, lagrangian gain, LP gain, rounds).
        """
        m = self.dv.size
        n_blocks = self.steps.start.size
        n_k = self.steps.dv.shape[1]
        taken = np.zeros(m, bool)
        alive = np.ones(m, bool)
        room = int(room)
        lam, lag_gain, lp_gain, rounds = 0.0, 0.0, 0.0, 0
        first = True
        while True:
            idx = np.flatnonzero(alive & ~taken)
            if idx.size == 0:
                break
            rounds += 1
            cs = np.cumsum(self.dv[idx])
            n = int(np.searchsorted(cs, room, side="right"))
            taken[idx[:n]] = True
            if n:
                room -= int(cs[n - 1])
            if first:
                lag_gain = float(self.dc[idx[:n]].sum())
                lp_gain = lag_gain
                if n < idx.size:
                    f = idx[n]
                    lam = float(self.gain[f])
                    lp_gain += self.dc[f] * room / self.dv[f]
                first = False
            if n == idx.size:
                break
            rest = idx[n:]
            kill = rest[self.dv[rest] > room]         # never fit again: the room only shrinks
            stop = np.full(n_blocks, n_k, np.int64)   # a killed step freezes its block from there
            np.minimum.at(stop, self.blk[kill], self.k[kill])
            alive &= self.k < stop[self.blk]
        n_taken = np.bincount(self.blk[taken], minlength=n_blocks)
        return n_taken, lam, lag_gain, lp_gain, rounds


@lru_cache(maxsize=1 << 16)
def _slot_texels(n_slots: int, block_size: int, max_texture: int) -> int:
    """Texels of the atlas holding ``n_slots`` blocks (memoised: the allocation asks many times)."""
    return int(np.prod(atlas_dims(n_slots * block_size ** 3, block_size, max_texture)))


def _atlas_voxels(packed: int, block_size: int, max_texture: int | None) -> int:
    if max_texture is None:
        return int(packed)
    return _slot_texels(max(1, -(-int(packed) // block_size ** 3)), block_size, max_texture)


def _fitting_slots(cap_slots: int, budget: int, block_size: int, max_texture: int) -> int:
    """The largest slot count <= ``cap_slots`` whose atlas has at most ``budget`` texels (0: none).

    ``atlas_dims`` prefers a near-cubic grid within 3 % of the smallest one, so the texel count
    is not monotone in the slot count: scan down (memoised; a few per cent of the slots at most).
    """
    n = int(cap_slots)
    while n >= 1 and _slot_texels(n, block_size, max_texture) > budget:
        n -= 1
    return n


def allocate(cost, visible, block_size: int, budget_voxels: int, *, max_texture: int | None = 2048,
             min_level=None, max_level=None) -> tuple[np.ndarray, AllocationInfo]:
    """Levels minimising ``sum_b cost[b, l_b]`` with the packed voxels and the atlas in budget.

    Parameters
    ----------
    cost : array_like (n_blocks, n_levels) float
        Cost of block ``b`` at level ``l``, e.g. ``W[b] * D[b, l]`` (``D[b, 0] = 0``); need not
        be monotone or convex in ``l``. Only finite values at allowed levels are read.
    visible : array_like (n_blocks,) bool
        Invisible blocks get ``INVISIBLE`` (-1) and no voxels.
    block_size : int
        Level ``l`` of a block takes ``(block_size >> l)^3`` voxels.
    budget_voxels : int
        Voxel budget; also the most texels the atlas may have.
    max_texture : int or None
        GL_MAX_3D_TEXTURE_SIZE: the atlas ``atlas_dims(packed, block_size, max_texture)`` must
        fit it and have at most ``budget_voxels`` texels. None: the budget bounds the packed
        voxels alone (no atlas rounding).
    min_level, max_level : int or array_like (n_blocks,), optional
        Finest and coarsest level each block may take (default 0 and ``n_levels - 1``).

    Returns
    -------
    levels : ndarray (n_blocks,) int8
        Level per block, ``INVISIBLE`` for invisible blocks.
    info : AllocationInfo
        Multiplier, voxels, atlas, cost, the LP lower bound and warnings. If even every
        visible block at its coarsest allowed level does not fit, those levels are returned
        with a warning (as :func:`mrviewer.preprocess.lod.thesis.select_lod` does).

    Raises
    ------
    ValueError
        On malformed input (shapes, levels, a non-finite cost at an allowed level), or from
        ``atlas_dims`` where the coarsest levels exceed even a ``max_texture``^3 atlas.

    Notes
    -----
    The result is the Lagrangian solution of Shoham & Gersho (1988) (exact for its own voxel
    total, by Everett's theorem) completed greedily by gain per voxel; its cost exceeds the
    optimum for the budget by less than the cost decrease of one hull step, the first that did
    not fit (``info.cost - info.lower_bound``). The cost table is meant to be the TF-based,
    view-weighted distortion of Ljung et al. (2004). See the module docstring for the tie rule.
    O(n_blocks n_levels log(n_blocks n_levels)).
    """
    cost, visible, bs, _, _, allowed = _check_inputs(cost, visible, block_size, min_level, max_level)
    n_blocks, n_levels = cost.shape
    budget = int(budget_voxels)
    warnings: list[str] = []
    if max_texture is not None:
        max_texture = int(max_texture)
        cap = (max_texture // bs) ** 3 * bs ** 3
        if cap < 1:
            raise ValueError(f"max_texture {max_texture} is smaller than a block ({bs})")
        if budget > cap:
            warnings.append(f"budget capped to {cap} voxels: the GPU's 3-D textures are at most "
                            f"{max_texture}^3")
            budget = cap

    steps = hull_steps(cost, bs, allowed=allowed)
    start = np.where(visible, steps.start, INVISIBLE)
    base_voxels = int(level_voxels(start, bs).sum())
    rows = np.arange(n_blocks)
    base_cost = float(cost[rows[visible], steps.start[visible]].sum())

    def finish(levels, target, lam, lag_gain, lp_gain, rounds):
        packed = int(level_voxels(levels, bs).sum())
        shape = atlas_dims(packed, bs, max_texture) if max_texture is not None else None
        lv = np.maximum(levels.astype(np.int64), 0)
        total = float(cost[rows, lv][visible].sum())
        info = AllocationInfo(lam=lam, packed_voxels=packed, target_voxels=int(target), atlas_shape=shape,
                              atlas_voxels=_atlas_voxels(packed, bs, max_texture), cost=total,
                              lagrangian_cost=base_cost - lag_gain, lower_bound=base_cost - lp_gain,
                              rounds=rounds, warnings=warnings)
        return levels.astype(np.int8), info

    if _atlas_voxels(base_voxels, bs, max_texture) > budget:
        atlas = "" if max_texture is None else f", an atlas of {_atlas_voxels(base_voxels, bs, max_texture)} texels"
        warnings.append(f"budget {budget} voxels is too small even with every visible block at its "
                        f"coarsest level ({base_voxels} voxels{atlas}): rendering them, over budget")
        return finish(start, budget, float("inf"), 0.0, 0.0, 0)

    greedy = _Greedy(steps)

    def levels_for(target):
        n_taken, lam, lag, lp, rounds = greedy.run(target - base_voxels)
        last = np.maximum(n_taken - 1, 0)           # the level after n_taken hull steps
        lv = np.where(n_taken > 0, steps.dst[rows, last], steps.start)
        return np.where(visible, lv, INVISIBLE), (lam, lag, lp, rounds)

    if max_texture is None:
        levels, extra = levels_for(budget)
        return finish(levels, budget, *extra)
    # The atlas: whole slots of bs^3 texels on a grid whose texel count must stay in budget.
    # Aim at the largest slot count that fits; where the levels' own slot count does not
    # (the count is not monotone, see _fitting_slots), aim below it. Ends: the base fits.
    slot = bs ** 3
    cap_slots = budget // slot
    while True:
        n_t = _fitting_slots(cap_slots, budget, bs, max_texture)
        target = max(n_t * slot, base_voxels)
        levels, extra = levels_for(target)
        packed = int(level_voxels(levels, bs).sum())
        if _atlas_voxels(packed, bs, max_texture) <= budget:
            return finish(levels, target, *extra)
        cap_slots = -(-packed // slot) - 1


def allocation_report(levels, pyramid, *, budget_mb: float, bytes_per_voxel: int = 2,
                      max_texture: int = 2048, warnings=(), strategy: str = LodStrategy.TF) -> LodReport:
    """The :class:`~mrviewer.preprocess.lod.report.LodReport` of allocated ``levels`` for ``pyramid``.

    Parameters
    ----------
    levels : ndarray (n_blocks,) int
        From :func:`allocate` (``INVISIBLE`` for invisible blocks).
    pyramid : BlockPyramid
        Gives the block size, the level count, the block count and the volume's shape.
    budget_mb : float
        The texture budget the levels were chosen for (reported, not enforced).
    bytes_per_voxel : int
    max_texture : int
        GL_MAX_3D_TEXTURE_SIZE, for the atlas shape.
    warnings : iterable of str
        E.g. ``info.warnings``.
    strategy : str
        The LOD strategy to name in the report.

    Returns
    -------
    LodReport
    """
    lv = np.asarray(levels).ravel()
    bs = pyramid.block_size
    if lv.size != pyramid.n_blocks or lv.max(initial=INVISIBLE) >= pyramid.n_levels:
        raise ValueError(f"levels must be {pyramid.n_blocks} values in -1..{pyramid.n_levels - 1}")
    packed = int(level_voxels(lv, bs).sum())
    counts = [int(np.count_nonzero(lv == l)) for l in range(pyramid.n_levels)]
    return LodReport(block_size=bs, counts=counts, invisible=int(np.count_nonzero(lv < 0)),
                     n_blocks=pyramid.n_blocks, full_voxels=int(np.prod(pyramid.shape)),
                     packed_voxels=packed, atlas_shape=atlas_dims(packed, bs, max_texture),
                     bytes_per_voxel=bytes_per_voxel, budget_mb=float(budget_mb),
                     warnings=list(warnings), strategy=strategy)
