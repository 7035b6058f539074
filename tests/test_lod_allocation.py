"""Level allocation under a voxel budget (mrviewer.preprocess.lod.allocation) against brute force."""
import itertools
import time

import numpy as np
import pytest

from mrviewer.preprocess.atlas_format import atlas_dims
from mrviewer.preprocess.lod.allocation import allocate, allocation_report, hull_steps, lagrangian_levels
from mrviewer.preprocess.lod.report import INVISIBLE, level_voxels


def random_cost(rng, n_blocks, n_levels, kind):
    """Cost tables with D[b, 0] = 0: monotone, non-convex / non-monotone, or with flat (zero) rows."""
    if kind == "monotone":
        c = np.cumsum(rng.random((n_blocks, n_levels)), axis=1)
    elif kind == "wild":                       # neither monotone nor convex in l
        c = rng.random((n_blocks, n_levels)) * rng.choice([1.0, 10.0], (n_blocks, 1))
    else:                                      # integer costs: exact ties, flat all-zero blocks
        c = rng.integers(0, 4, (n_blocks, n_levels)).astype(float)
        c[rng.random(n_blocks) < 0.3] = 0.0
    c[:, 0] = 0.0
    return c * rng.random((n_blocks, 1))


def brute_force(cost, block_size, budget, visible, allowed_levels=None):
    """The optimum over every level assignment of the visible blocks (levels, cost); None if infeasible."""
    n_blocks, n_levels = cost.shape
    vis = np.flatnonzero(visible)
    choices = [list(range(n_levels)) if allowed_levels is None else allowed_levels[b] for b in vis]
    combos = np.array(list(itertools.product(*choices)), dtype=np.int64).reshape(-1, vis.size)
    vox = (block_size >> combos) ** 3
    tot = cost[vis[None, :], combos].sum(axis=1)
    ok = vox.sum(axis=1) <= budget
    if not ok.any():
        return None
    return float(tot[ok].min())


def hull_levels(cost, block_size):
    """Per block, the levels on its hull (from hull_steps)."""
    st = hull_steps(cost, block_size)
    out = []
    for b in range(cost.shape[0]):
        lv = [int(st.start[b])] + [int(d) for d, v in zip(st.dst[b], st.valid[b]) if v]
        out.append(lv)
    return out


def total_cost(cost, levels, visible):
    return float(cost[np.flatnonzero(visible), levels[visible].astype(np.int64)].sum())


KINDS = ("monotone", "wild", "ties")


def test_against_brute_force_on_tiny_instances():
    """Never over budget; between the LP lower bound and that bound plus one hull step.

    The bound: the LP relaxation (the sorted prefix plus the fitting fraction of the first hull
    step that did not fit) is <= the integer optimum, and the allocation is <= the prefix, so
    allocation - optimum < the cost decrease of that one step <= the largest hull step.
    """
    rng = np.random.default_rng(1)
    worst_gap, worst_rel, exact, n = 0.0, 0.0, 0, 0
    exact_hull = 0
    for trial in range(400):
        n_blocks = int(rng.integers(4, 7))
        n_levels = int(rng.integers(3, 6))
        bs = 1 << (n_levels - 1) if trial % 2 else 16
        cost = random_cost(rng, n_blocks, n_levels, KINDS[trial % 3])
        visible = rng.random(n_blocks) < 0.85
        vox = (bs >> np.arange(n_levels)) ** 3
        lo_v, hi_v = int(vox[-1]) * int(visible.sum()), int(vox[0]) * int(visible.sum())
        budget = int(rng.integers(lo_v, hi_v + 1))
        levels, info = allocate(cost, visible, bs, budget, max_texture=None)
        assert levels.dtype == np.int8 and levels.shape == (n_blocks,)
        assert np.all(levels[~visible] == INVISIBLE) and np.all(levels[visible] >= 0)
        packed = int(level_voxels(levels, bs).sum())
        assert packed <= budget and packed == info.packed_voxels and not info.warnings
        ours = total_cost(cost, levels, visible)
        assert ours == pytest.approx(info.cost, abs=1e-12)
        opt = brute_force(cost, bs, budget, visible)
        hull_opt = brute_force(cost, bs, budget, visible, hull_levels(cost, bs))
        assert opt <= hull_opt + 1e-12
        assert info.lower_bound <= opt + 1e-9           # the LP bound is a true lower bound
        assert ours >= opt - 1e-9
        st = hull_steps(cost, bs)
        max_step = float(st.dc[visible].max(initial=0.0))
        gap = ours - opt
        assert gap <= ours - info.lower_bound + 1e-9 <= max_step + 1e-9
        worst_gap = max(worst_gap, gap)
        worst_rel = max(worst_rel, gap / max_step if max_step > 0 else 0.0)
        exact += gap <= 1e-9
        exact_hull += ours - hull_opt <= 1e-9
        n += 1
    print(f"\nallocation vs brute force, {n} instances: optimal in {exact}, hull-optimal in {exact_hull}; "
          f"worst gap {worst_gap:.4g} = {worst_rel:.3f} of the largest hull step")
    assert exact > n // 2          # near-optimal in practice, not just within the bound


def test_lagrangian_solution_is_optimal_for_its_own_voxels():
    """Everett: at a budget equal to the voxels of argmin cost + lam * voxels, the allocation is optimal.

    The brute-force Lagrangian (lagrangian_levels scans every level, not the hull) sets the
    budget, so a point missing from the hull, or a wrong order of the steps, shows as a gap.
    """
    rng = np.random.default_rng(2)
    for trial in range(300):
        n_blocks, n_levels = int(rng.integers(4, 7)), int(rng.integers(3, 6))
        bs = 16
        cost = random_cost(rng, n_blocks, n_levels, ("monotone", "wild")[trial % 2])
        visible = np.ones(n_blocks, bool)
        lam = float(np.exp(rng.uniform(np.log(1e-5), np.log(1.0))))
        lag = lagrangian_levels(cost, lam, bs)
        budget = int(level_voxels(lag, bs).sum())
        levels, info = allocate(cost, visible, bs, budget, max_texture=None)
        opt = brute_force(cost, bs, budget, visible)
        assert total_cost(cost, lag, visible) == pytest.approx(opt, rel=1e-12, abs=1e-12)
        assert info.cost == pytest.approx(opt, rel=1e-12, abs=1e-12)
        assert info.lagrangian_cost == pytest.approx(opt, rel=1e-12, abs=1e-12)


def test_hull_steps_are_convex_and_reach_the_cheapest_level():
    rng = np.random.default_rng(3)
    cost = random_cost(rng, 500, 5, "wild")
    st = hull_steps(cost, 16)
    gain = np.where(st.valid, st.dc / np.maximum(st.dv, 1), np.inf)
    # decreasing gains along each hull; valid steps first
    assert np.all(np.diff(np.where(st.valid, gain, -1.0), axis=1) <= 1e-12)
    assert np.all(st.valid[:, 1:] <= st.valid[:, :-1])
    assert np.all(st.dv[st.valid] > 0) and np.all(st.dc[st.valid] >= 0)
    end = np.where(st.valid.any(axis=1), st.dst[np.arange(500), st.valid.sum(axis=1) - 1], st.start)
    # the walk ends at the finest level of minimum cost (level 0 here: D[b, 0] = 0)
    assert np.all(end == 0)
    # a general table (level 0 not the cheapest): the hull ends at the cheapest level, never finer
    cost2 = rng.random((500, 5))
    st2 = hull_steps(cost2, 16)
    n2 = st2.valid.sum(axis=1)
    end2 = np.where(n2 > 0, st2.dst[np.arange(500), np.maximum(n2 - 1, 0)], st2.start)
    assert np.array_equal(end2, np.argmin(cost2, axis=1))
    levels, info = allocate(cost2, np.ones(500, bool), 16, 500 * 16 ** 3, max_texture=None)
    assert np.array_equal(levels, np.argmin(cost2, axis=1)) and info.cost == pytest.approx(cost2.min(axis=1).sum())


def test_large_budget_gives_level_zero_and_ties_prefer_finer():
    rng = np.random.default_rng(4)
    bs, n_blocks = 16, 50
    cost = random_cost(rng, n_blocks, 5, "ties")
    cost[:10] = 0.0                            # flat TF output: every level costs 0
    visible = rng.random(n_blocks) < 0.8
    visible[:10] = True
    full = int(visible.sum()) * bs ** 3
    levels, info = allocate(cost, visible, bs, full, max_texture=None)
    assert np.all(levels[visible] == 0) and np.all(levels[~visible] == INVISIBLE)
    assert info.cost == 0.0 and info.lam == 0.0
    # with the atlas: a budget of exactly the level-0 atlas suffices
    need = int(np.prod(atlas_dims(full, bs, 2048)))
    levels, info = allocate(cost, visible, bs, need)
    assert np.all(levels[visible] == 0)
    # Tie rule: zero-gain steps (finer at equal cost) come after every step of positive gain,
    # then in block order. 10 flat blocks, 10 with cost rising to the coarsest level.
    cost = np.zeros((20, 5))
    cost[10:] = np.arange(5.0)
    visible = np.ones(20, bool)
    for extra, n_fine in ((0, 0), (5 * (bs ** 3 - 1), 5), (10 * (bs ** 3 - 1), 10)):
        budget = 10 * bs ** 3 + 10 + extra
        levels, info = allocate(cost, visible, bs, budget, max_texture=None)
        assert np.all(levels[10:] == 0)                    # positive gains first
        assert np.all(levels[:n_fine] == 0) and np.all(levels[n_fine:10] == 4)
    # Budget short of level 0 for the rising blocks: they take it all (level 1 = 512 voxels each,
    # the next step 3584 does not fit), the flat blocks stay coarsest ...
    levels, info = allocate(cost, visible, bs, 10 * 512 + 10, max_texture=None)
    assert np.all(levels[10:] == 1) and np.all(levels[:10] == 4)
    # ... and 100 voxels more, which no rising block can use, refine flat blocks in block order.
    levels2, info2 = allocate(cost, visible, bs, 10 * 512 + 110, max_texture=None)
    assert np.all(levels2[10:] == 1) and info2.cost == info.cost
    assert list(levels2[:10]) == [2, 3, 3, 3, 3, 3, 4, 4, 4, 4]    # 63 + 5 * 7 voxels


def test_tiny_budget_returns_coarsest_levels_with_warning():
    rng = np.random.default_rng(5)
    cost = random_cost(rng, 40, 5, "monotone")
    visible = rng.random(40) < 0.5
    levels, info = allocate(cost, visible, 16, int(visible.sum()) - 1, max_texture=None)
    assert np.all(levels[visible] == 4) and np.all(levels[~visible] == INVISIBLE)
    assert info.warnings and "too small" in info.warnings[0]
    # with the atlas the coarsest blocks need a whole 16^3 slot: a budget below it warns too
    levels, info = allocate(cost, visible, 16, 16 ** 3 - 1)
    assert np.all(levels[visible] == 4) and info.warnings
    levels, info = allocate(cost, visible, 16, 16 ** 3)     # one slot: fits, and is used
    assert not info.warnings and info.atlas_voxels == 16 ** 3
    assert np.all(levels[visible] < 4) and info.packed_voxels <= 16 ** 3
    # min/max levels: the coarsest allowed level is the floor
    levels, info = allocate(cost, visible, 16, 1, max_texture=None, max_level=2)
    assert np.all(levels[visible] == 2) and info.warnings


def test_atlas_constraint_with_small_max_texture():
    """The atlas's texels (near-cubic grid of whole slots) never exceed the budget."""
    rng = np.random.default_rng(6)
    bs = 8
    for trial in range(200):
        n_blocks = int(rng.integers(20, 300))
        cost = random_cost(rng, n_blocks, 4, KINDS[trial % 3])
        visible = rng.random(n_blocks) < 0.9
        max_texture = int(rng.choice([32, 48, 64, 96]))
        cap = (max_texture // bs) ** 3 * bs ** 3
        budget = int(rng.integers(bs ** 3, min(cap, int(visible.sum()) * bs ** 3) + 2 * bs ** 3))
        levels, info = allocate(cost, visible, bs, budget, max_texture=max_texture)
        packed = int(level_voxels(levels, bs).sum())
        shape = atlas_dims(packed, bs, max_texture)
        assert info.atlas_shape == shape and max(shape) <= max_texture
        if not info.warnings or all("capped" in w for w in info.warnings):
            assert int(np.prod(shape)) <= min(budget, cap)
        else:
            base = np.where(visible, 3, INVISIBLE)
            assert np.array_equal(levels, base)
        assert np.all(levels[~visible] == INVISIBLE)


def test_more_budget_never_costs_more():
    rng = np.random.default_rng(7)
    for trial in range(30):
        n_blocks = int(rng.integers(50, 400))
        cost = random_cost(rng, n_blocks, 5, KINDS[trial % 3])
        visible = rng.random(n_blocks) < 0.8
        nv = int(visible.sum())
        budgets = np.unique(rng.integers(nv, nv * 16 ** 3 + 1, 40))
        prev = np.inf
        for b in budgets:
            c = allocate(cost, visible, 16, int(b), max_texture=None)[1].cost
            assert c <= prev + 1e-9, (trial, b)
            prev = c
        prev = np.inf
        for b in budgets[budgets >= 16 ** 3]:
            c = allocate(cost, visible, 16, int(b), max_texture=256)[1].cost
            assert c <= prev + 1e-9, (trial, b)
            prev = c


def test_level_bounds_and_invisible_blocks():
    rng = np.random.default_rng(8)
    n_blocks = 200
    cost = random_cost(rng, n_blocks, 5, "wild")
    visible = rng.random(n_blocks) < 0.7
    lo = rng.integers(0, 3, n_blocks)
    hi = lo + rng.integers(0, 3, n_blocks)
    for budget in (10 ** 4, 10 ** 5, 10 ** 6):
        levels, info = allocate(cost, visible, 16, budget, max_texture=None, min_level=lo, max_level=hi)
        v = visible
        assert np.all(levels[v] >= lo[v]) and np.all(levels[v] <= hi[v])
        assert np.all(levels[~v] == INVISIBLE)
        assert info.packed_voxels <= budget or info.warnings
    with pytest.raises(ValueError):
        allocate(cost, visible, 16, 10 ** 5, min_level=3, max_level=2)
    with pytest.raises(ValueError):
        allocate(cost[:, :4], visible, 4, 10 ** 5)        # 4 levels need blocks of >= 8
    bad = cost.copy()
    bad[np.flatnonzero(visible)[0], 1] = np.nan
    with pytest.raises(ValueError):
        allocate(bad, visible, 16, 10 ** 5)
    bad[~visible] = np.nan                                # NaN where invisible: never read
    bad[visible] = cost[visible]
    allocate(bad, visible, 16, 10 ** 5)


def test_allocation_report_counts_levels():
    from mrviewer.preprocess.blocking import BlockPyramid
    rng = np.random.default_rng(9)
    grid = (2, 3, 4)
    n = int(np.prod(grid))
    pyr = BlockPyramid(block_size=8, grid=grid, shape=(16, 24, 32), dtype=np.dtype(np.int16), pad_value=0.0,
                       value_range=(0.0, 1.0), levels={}, bmin=np.zeros(n), bmax=np.zeros(n),
                       bmean=np.zeros(n, np.float32), hist=np.zeros((n, 32), np.uint8))
    cost = random_cost(rng, n, 4, "monotone")
    visible = rng.random(n) < 0.7
    levels, info = allocate(cost, visible, 8, 4000)
    rep = allocation_report(levels, pyr, budget_mb=4000 * 2 / 2 ** 20, warnings=info.warnings)
    assert sum(rep.counts) + rep.invisible == n and rep.invisible == int((~visible).sum())
    assert rep.packed_voxels == info.packed_voxels and rep.atlas_shape == info.atlas_shape
    assert rep.full_voxels == 16 * 24 * 32 and rep.strategy == "tf"


def test_speed_32k_blocks():
    """32^3 blocks x 5 levels: printed, not asserted (the target is well under 50 ms)."""
    rng = np.random.default_rng(10)
    n_blocks = 32 ** 3
    cost = random_cost(rng, n_blocks, 5, "wild")
    visible = rng.random(n_blocks) < 0.7
    for budget in (10 ** 6, 16 * 2 ** 20 // 2):
        allocate(cost, visible, 16, budget)
        ts = []
        for _ in range(5):
            t = time.perf_counter()
            levels, info = allocate(cost, visible, 16, budget)
            ts.append(time.perf_counter() - t)
        assert info.atlas_voxels <= budget
        print(f"\nallocate 32768 blocks x 5 levels, budget {budget}: median {1e3 * np.median(ts):.1f} ms "
              f"(min {1e3 * min(ts):.1f}), {info.rounds} greedy rounds")
