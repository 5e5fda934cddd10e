"""Streaming training-pair rule: visits per trajectory loop, spacing, rejection, order independence,
agreement with the batch ``training_pairs``, bounded memory."""
from __future__ import annotations

import itertools

import numpy as np

from icdc_ros.geometry import FrameSet, make_pose, training_pairs
from icdc_ros.geometry.training_stream import SpatialIndex, StreamFrame, TrainingRule, TrainingStream

R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looks along world +x


def frames(traj, xs, t0_s=0.0, dt_s=0.2, y=0.0, backwards=False):
    rot = np.diag([-1.0, -1.0, 1.0]) @ R if backwards else R
    return [StreamFrame(f"{traj}/cam0/{int((t0_s + k * dt_s) * 1e9)}", traj, int((t0_s + k * dt_s) * 1e9),
                        make_pose(rot, [x, y, 1.5])) for k, x in enumerate(xs)]


def run(stream, seq):
    out = [p for f in seq for p in stream.add(f)] + stream.flush()
    return [(a.name, b.name) for a, b in out]


def test_references_and_two_spaced_queries_per_visit():
    a, b = frames("A", np.arange(0, 30, 0.5)), frames("B", np.arange(0, 30, 1.0) + 0.3, t0_s=100)
    x_of = {f.name: f.center[0] for f in a + b}
    s = TrainingStream(TrainingRule(query_spacing_m=2.0))
    pairs = run(s, a + b)
    refs = sorted({x_of[p[0]] for p in pairs if p[0].startswith("A")})
    assert refs == [0, 6, 12, 18, 24]  # every 6 m
    by_ref = {}
    for r, q in pairs:
        by_ref.setdefault((r, q.split("/")[0]), []).append(x_of[q])
    assert len(by_ref) == 20 and all(1 <= len(xs) <= 2 for xs in by_ref.values())
    assert all(abs(xs[0] - xs[1]) >= 2.0 for xs in by_ref.values() if len(xs) == 2)  # spaced out
    assert all(abs(x_of[q] - x_of[r]) <= 6.0 for r, q in pairs)
    assert s.stats["rejected_identical"] > 0 and s.stats["rejected_degenerate"] > 0
    assert all(r != q and (r[0] != q[0] or abs(x_of[q] - x_of[r]) >= 1.0) for r, q in pairs)


def test_each_trajectory_loop_is_its_own_visit():
    """B drives past the same place twice (two loops, 60 s apart): up to 2 queries per loop."""
    a = frames("A", [0.0])
    loop = list(np.arange(-8, 9, 1.0))
    b = frames("B", loop, t0_s=10) + frames("B", loop, t0_s=70)
    pairs = run(TrainingStream(), a + b)
    qs = [q for r, q in pairs if r == a[0].name and q.startswith("B")]
    t = sorted(int(q.split("/")[2]) / 1e9 for q in qs)
    assert len(qs) == 4 and sum(x < 60 for x in t) == 2 and sum(x > 60 for x in t) == 2


def test_pairs_do_not_depend_on_interleaving():
    a = frames("A", np.arange(0, 40, 2.5))
    b = frames("B", np.arange(0, 40, 2.5) + 1.0, y=0.5)
    c = frames("C", np.arange(40, 0, -2.5), y=-0.5, backwards=True)  # driving the other way: never covisible
    seqs = [a + b + c, b + c + a, [f for trip in itertools.zip_longest(a, b, c) for f in trip if f is not None]]
    results = [sorted(run(TrainingStream(), s)) for s in seqs]
    assert results[0] == results[1] == results[2] and len(results[0]) > 20
    assert not any(q.startswith("C") or r.startswith("C") for r, q in results[0] if r[0] != q[0])


def test_agrees_with_batch_training_pairs_for_cross_domain_single_pass():
    rng = np.random.default_rng(3)
    xa, xb = np.cumsum(rng.uniform(1.5, 3.0, 40)), np.cumsum(rng.uniform(1.5, 3.0, 40))
    a, b = frames("A", xa), frames("B", xb, t0_s=100, y=0.7)
    rule = TrainingRule(query_spacing_m=0.0, visit_gap_s=1e6)
    stream = sorted((r, q) for r, q in run(TrainingStream(rule), a + b) if r[0] == "A" and q[0] == "B")
    fa = FrameSet("A", [f.name for f in a], np.stack([f.T_w_c for f in a]))
    fb = FrameSet("B", [f.name for f in b], np.stack([f.T_w_c for f in b]))
    batch = sorted(training_pairs(fa, [fb]))
    assert stream == batch and len(batch) > 20


def test_bad_pose_and_out_of_order_are_rejected():
    s = TrainingStream()
    f = frames("A", [0.0, 1.0])
    bad = StreamFrame("A/cam0/5", "A", 5, np.full((4, 4), np.nan))
    assert s.add(bad) == [] and s.stats["rejected_bad_pose"] == 1
    s.add(f[1])
    assert s.add(f[0]) == [] and s.stats["rejected_out_of_order"] == 1


def test_index_is_bounded_by_space_not_time():
    idx = SpatialIndex(cell_m=2.0, cap=4)
    still = frames("A", [0.5] * 100)  # a car standing still for 20 s
    evicted = [idx.add(f) for f in still]
    assert sum(e is not None for e in evicted) == 96 and idx.evicted == 96 and len(idx) == 4
    assert [f.name for f in idx] == [f.name for f in still[-4:]]  # the newest are kept
    assert evicted[4] is still[0]  # the oldest goes first
    other = frames("B", [0.5] * 4)  # another trajectory has a cap of its own in the same cell
    assert all(idx.add(f) is None for f in other) and len(idx) == 8
    s = TrainingStream(TrainingRule(max_frames_per_cell=4))
    run(s, frames("A", np.r_[[0.5] * 100, np.arange(1, 200, 1.0)]))
    assert len(s.frames["A"]) <= 4 * 101 and s.stats["evicted_cell_full"] >= 96
    assert max(len(c) for c in s.frames["A"].cells.values()) == 4
    # a far-away earlier frame remains a partner however much time passes
    a_late = frames("B", [0.2], t0_s=1e5)
    pairs = run(s, a_late)
    assert any(q.startswith("A") for r, q in pairs)


def looped(traj, loops, xs, y=0.0, period_s=60.0, t0_s=0.0):
    """``loops`` passes of a trajectory over the same positions (stamps shifted per pass, as a looped
    player sends them), each frame with a payload of its own (tiny image + depth)."""
    out = []
    for k in range(loops):
        for f in frames(traj, xs, t0_s=t0_s + k * period_s, y=y):
            out.append(StreamFrame(f.name, f.traj, f.stamp_ns, f.T_w_c,
                                   (np.zeros((6, 8), np.uint8), np.full((6, 8), 5.0, np.float32))))
    return out


def held_bytes(stream):
    return sum(a.nbytes for f in stream.held() for a in f.payload)


def test_long_looped_stream_keeps_a_bounded_index():
    """2000 frames: two trajectories looping 50 times over the same 40 m. The frames held (index,
    references, open visits) stop growing once each cell holds its cap of the newest loops."""
    xs = np.arange(0.0, 40.0, 2.0)
    seq = [f for pair in zip(looped("A", 50, xs), looped("B", 50, xs + 0.3, y=0.4, t0_s=30.0)) for f in pair]
    assert len(seq) == 2000
    rule = TrainingRule(max_frames_per_cell=3)
    s = TrainingStream(rule)
    held, nbytes, pairs = [], [], 0
    for k, f in enumerate(seq):
        pairs += len(s.add(f))
        if (k + 1) % 200 == 0:
            held.append(len(s.held()))
            nbytes.append(held_bytes(s))
    cells = len(s.frames["A"].cells) + len(s.frames["B"].cells)
    assert cells == 40  # 20 cells per trajectory
    bound = 2 * cells * rule.max_frames_per_cell  # index, and references kept within their own cap
    assert max(held) <= bound and held[-1] == held[4]  # flat after a few loops
    assert nbytes[-1] == nbytes[4] == held[-1] * (48 + 4 * 48)
    assert s.stats["evicted_cell_full"] == 2000 - cells * rule.max_frames_per_cell
    assert max(len(c) for idx in s.frames.values() for c in idx.cells.values()) == 3
    newest = {f.name for f in s.frames["A"]}
    assert newest == {f.name for f in seq if f.traj == "A" and f.stamp_ns >= int(47 * 60e9)}
    assert pairs > 0 and s.stats["frames"] == 2000


def test_below_the_cap_pairs_equal_an_unbounded_index():
    """A short stream (three loops of two trajectories, ≤ 3 frames per trajectory and cell): the same
    pairs, in the same order, as an index that never evicts."""
    rng = np.random.default_rng(5)
    xs = np.cumsum(rng.uniform(2.0, 3.0, 15))  # at most one frame per 2 m cell and loop
    seq = looped("A", 3, xs) + looped("B", 3, xs + 0.5, y=0.6, t0_s=500.0)
    bounded = TrainingStream(TrainingRule(max_frames_per_cell=3))
    unbounded = TrainingStream(TrainingRule(max_frames_per_cell=10 ** 9))
    pb, pu = run(bounded, seq), run(unbounded, seq)
    assert pb == pu and len(pb) > 50
    assert bounded.stats["evicted_cell_full"] == bounded.stats["evicted_refs_cell_full"] == 0
    # one loop more and the cap binds: the pairs differ (the check above can fail)
    seq4 = looped("A", 4, xs) + looped("B", 4, xs + 0.5, y=0.6, t0_s=500.0)
    b4, u4 = TrainingStream(TrainingRule(max_frames_per_cell=3)), TrainingStream(TrainingRule(max_frames_per_cell=10 ** 9))
    assert run(b4, seq4) != run(u4, seq4) and b4.stats["evicted_cell_full"] > 0
