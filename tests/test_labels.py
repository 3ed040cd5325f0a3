"""The label pipeline against the paper's equations (sections on labels, V_bin, takeovers)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vfjax import labels as L
from vfjax import labels_np
from vfjax.config import ABLATION_SHAPES

GAMMA = 0.99
PAD = 256  # every property test pads to this length, so each jitted function compiles once


def v_mc(n, n_stages, stages_done=None, shape="mc-smooth", gamma=GAMMA, **kw):
    ep = L.synthetic_episode(n, n_stages, stages_done)
    return np.asarray(
        L.episode_labels(ep, L.LabelParams.create(shape=shape, gamma=gamma, **kw)).v_mc
    )


# ------------------------------------------------------------------- the equations, by hand


def test_success_curve_endpoints_for_a_typical_episode():
    v = v_mc(147, 6)
    assert v[0] == pytest.approx(0.99**146, rel=1e-5)
    assert v[0] == pytest.approx(0.2305, abs=5e-5)
    assert v[-1] == 1.0
    assert np.all(np.diff(v) > 0)


def test_k_fail_is_the_completed_stage_fraction_of_the_episode():
    # floor(4/6 * 147) = 98 exactly; a float product would give 97.99999 and floor to 97.
    assert int(L.k_fail_index(4, 6, 147)) == 98
    assert int(L.k_fail_index(1, 6, 147)) == 24
    assert int(L.k_fail_index(0, 6, 147)) == 0
    assert int(L.k_fail_index(6, 6, 147)) == 147


@pytest.mark.parametrize("stages_done", [0, 1, 2, 4, 5])
def test_mc_smooth_follows_success_then_decays_by_gamma_without_a_jump(stages_done):
    n, n_stages = 147, 6
    k_fail = stages_done * n // n_stages
    succ, fail = v_mc(n, n_stages), v_mc(n, n_stages, stages_done)
    np.testing.assert_allclose(fail[: k_fail + 1], succ[: k_fail + 1], rtol=1e-6)
    np.testing.assert_allclose(fail[k_fail + 1 :] / fail[k_fail:-1], GAMMA, rtol=1e-5)
    # No jump anywhere: consecutive samples differ by at most a factor of gamma.
    ratio = fail[1:] / fail[:-1]
    assert np.all((ratio >= GAMMA * (1 - 1e-5)) & (ratio <= 1 / GAMMA * (1 + 1e-5)))


def test_paper_figure_peaks_for_failures_at_patty_cheese_lettuce():
    # The label figure's caption: peaks 0.33 (patty), 0.41 (cheese), 0.64 (lettuce). They come
    # out of Eq. label_fail with N_s = 6 and N = 133 samples (a 66.5 s episode).
    peaks = [v_mc(133, 6, s).max() for s in (1, 2, 4)]
    np.testing.assert_allclose(peaks, [0.33, 0.41, 0.64], atol=0.005)


def test_outcome_scaled_leaks_the_outcome_at_k0_and_mc_smooth_does_not():
    succ = v_mc(147, 6)
    smooth = v_mc(147, 6, 2, "mc-smooth")
    scaled = v_mc(147, 6, 2, "outcome-scaled")
    assert smooth[0] == succ[0]
    assert scaled[0] == pytest.approx(2 / 6 * succ[0], rel=1e-6)
    assert abs(scaled[0] - succ[0]) > 0.1


def test_cliff_is_the_success_curve_then_zero_from_k_fail():
    succ, cliff = v_mc(147, 6), v_mc(147, 6, 2, "cliff")
    k_fail = 2 * 147 // 6
    np.testing.assert_allclose(cliff[:k_fail], succ[:k_fail], rtol=1e-6)
    assert np.all(cliff[k_fail:] == 0.0)


def test_c_linear_goes_from_success_start_to_partial_credit():
    c_lin = v_mc(147, 6, 3, "c-linear")
    k_fail = 3 * 147 // 6
    assert c_lin[0] == pytest.approx(v_mc(147, 6)[0])
    # alpha = (k_fail - 1) / k_fail at the last pre-failure frame: almost all c = 0.5.
    assert c_lin[k_fail - 1] == pytest.approx(0.5, abs=0.01)
    assert np.all(c_lin[k_fail:] == 0.0)


def test_c_late_keeps_the_success_curve_until_the_last_quarter():
    succ, late = v_mc(147, 6), v_mc(147, 6, 4, "c-late")
    k_fail = 98
    k_start = int(np.floor(0.75 * k_fail))
    np.testing.assert_allclose(late[: k_start + 1], succ[: k_start + 1], rtol=1e-6)
    assert late[k_fail - 1] == pytest.approx(4 / 6, abs=0.02)
    assert np.all(late[k_fail:] == 0.0)
    # rho = 1 diverges from the first frame: C-late becomes C-linear.
    np.testing.assert_allclose(v_mc(147, 6, 4, "c-late", rho=1.0), v_mc(147, 6, 4, "c-linear"))


def test_flat_zero_is_zero_on_failures_and_the_success_curve_on_successes():
    assert np.all(v_mc(147, 6, 3, "flat-zero") == 0.0)
    np.testing.assert_array_equal(v_mc(147, 6, None, "flat-zero"), v_mc(147, 6))


def test_shape_registry_has_the_five_shapes_and_the_baseline_in_order():
    assert ABLATION_SHAPES == ("mc-smooth", "outcome-scaled", "cliff", "c-linear", "c-late")
    assert L.SHAPE_NAMES[-1] == "flat-zero"
    with pytest.raises(ValueError, match="did you mean 'cliff'"):
        L.shape_index("clif")


# ------------------------------------------------------------------ against the oracle, jitted

_jit_labels = jax.jit(L.episode_labels)


@settings(max_examples=80, deadline=None)
@given(
    n=st.integers(1, PAD),
    n_stages=st.integers(1, 8),
    data=st.data(),
    gamma=st.floats(0.9, 0.999),
    shape=st.sampled_from(L.SHAPE_NAMES),
)
def test_every_shape_matches_the_frame_by_frame_transcription(n, n_stages, data, gamma, shape):
    stages_done = data.draw(st.integers(0, n_stages))
    ep = L.synthetic_episode(n, n_stages, stages_done, length=PAD)
    got = _jit_labels(ep, L.LabelParams.create(shape=shape, gamma=gamma))
    want = labels_np.failure_label(shape, n, n_stages, stages_done, gamma)
    v = np.asarray(got.v_mc)
    np.testing.assert_allclose(v[:n], want, rtol=2e-4, atol=1e-6)
    assert np.all((v >= 0.0) & (v <= 1.0))
    assert np.all(v[n:] == 0.0) and not np.any(np.asarray(got.valid)[n:])


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, PAD), gamma=st.floats(0.9, 0.999), shape=st.sampled_from(L.SHAPE_NAMES))
def test_successes_follow_the_success_curve_under_every_shape(n, gamma, shape):
    ep = L.synthetic_episode(n, 4, None, length=PAD)
    got = np.asarray(_jit_labels(ep, L.LabelParams.create(shape=shape, gamma=gamma)).v_mc)
    np.testing.assert_allclose(got[:n], labels_np.success_label(n, gamma), rtol=2e-4)
    assert got[n - 1] == pytest.approx(1.0)


def test_jitted_equals_eager():
    t = np.arange(60) * 0.5
    ep = L.pack_episode(
        60,
        t,
        success=False,
        n_stages=4,
        stages_done=2,
        t_fail=20.0,
        intervals=((5.0, 9.0, 0.3),),
        takeover=(t >= 12) & (t < 15),
    )
    for shape in L.SHAPE_NAMES:
        for route in (False, True):
            p = L.LabelParams.create(shape=shape, use_intervals=route)
            eager, jitted = L.episode_labels(ep, p), _jit_labels(ep, p)
            for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_one_compiled_program_holds_every_shape():
    traces = []

    @jax.jit
    def f(ep, p):
        traces.append(1)
        return L.episode_labels(ep, p).v_mc

    ep = L.synthetic_episode(100, 6, 3)
    for name in L.SHAPE_NAMES:
        got = f(ep, L.LabelParams.create(shape=name))
        np.testing.assert_allclose(got, v_mc(100, 6, 3, name), rtol=1e-6)
    assert len(traces) == 1


def test_vmap_over_label_parameters_matches_separate_runs():
    ep = L.synthetic_episode(120, 6, 2)
    names = ABLATION_SHAPES
    params = jax.tree.map(
        lambda *xs: jnp.stack(xs),
        *[
            L.LabelParams.create(shape=s, gamma=g)
            for s, g in zip(names, [0.95, 0.97, 0.99, 0.98, 0.99], strict=True)
        ],
    )
    batched = jax.jit(jax.vmap(L.episode_labels, in_axes=(None, 0)))(ep, params)
    for i, (s, g) in enumerate(zip(names, [0.95, 0.97, 0.99, 0.98, 0.99], strict=True)):
        np.testing.assert_allclose(batched.v_mc[i], v_mc(120, 6, 2, s, gamma=g), rtol=1e-6)


def test_batch_labels_over_episodes_of_different_lengths():
    eps = [L.synthetic_episode(n, 6, s, length=50) for n, s in [(50, None), (30, 2), (7, 0)]]
    out = jax.jit(L.batch_labels)(L.stack(eps), L.LabelParams.create())
    assert out.v_mc.shape == (3, 50)
    np.testing.assert_allclose(out.v_mc[1, :30], v_mc(30, 6, 2), rtol=1e-6)
    assert np.asarray(out.valid).sum(axis=1).tolist() == [50, 30, 7]


# --------------------------------------------------------------------------- V_bin and masks


def test_single_point_vbin_is_one_before_t_fail():
    t = np.arange(40) * 0.5
    ep = L.pack_episode(40, t, success=False, n_stages=4, stages_done=2, t_fail=12.25)
    out = L.episode_labels(ep, L.LabelParams.create(use_takeovers=False))
    np.testing.assert_array_equal(out.v_bin, (t < 12.25).astype(np.float32))
    np.testing.assert_array_equal(out.bin_mask, np.ones(40))
    # Without a failure time the stage fraction stands in: 1{k < k_fail}, k_fail = 20.
    ep = L.pack_episode(40, t, success=False, n_stages=4, stages_done=2)
    out = L.episode_labels(ep, L.LabelParams.create())
    np.testing.assert_array_equal(out.v_bin, (np.arange(40) < 20).astype(np.float32))
    # A success is good everywhere.
    out = L.episode_labels(L.synthetic_episode(40, 4), L.LabelParams.create())
    assert np.all(np.asarray(out.v_bin) == 1.0)


def test_interval_vbin_is_zero_inside_half_open_intervals():
    t = np.arange(40) * 0.5  # 0 .. 19.5 s
    intervals = ((2.0, 3.5, 0.0), (10.0, 10.5, 0.0), (18.0, 25.0, 0.0))
    ep = L.pack_episode(40, t, success=True, n_stages=4, intervals=intervals)
    out = L.episode_labels(ep, L.LabelParams.create(use_intervals=True))
    bad = ((t >= 2.0) & (t < 3.5)) | ((t >= 10.0) & (t < 10.5)) | (t >= 18.0)
    np.testing.assert_array_equal(out.v_bin, (~bad).astype(np.float32))
    # A recovered mistake on a success changes neither V_mc's curve (severity 0) ...
    np.testing.assert_allclose(out.v_mc, v_mc(40, 4), rtol=1e-6)
    # ... and the single-point route ignores intervals altogether.
    out = L.episode_labels(ep, L.LabelParams.create(use_intervals=False))
    assert np.all(np.asarray(out.v_bin) == 1.0)


def test_interval_route_falls_back_to_the_single_point_without_intervals():
    t = np.arange(40) * 0.5
    ep = L.pack_episode(40, t, success=False, n_stages=4, stages_done=1, t_fail=15.0)
    out = L.episode_labels(ep, L.LabelParams.create(use_intervals=True))
    np.testing.assert_array_equal(out.v_bin, (t < 15.0).astype(np.float32))


def test_severity_dips_v_mc_with_a_trapezoid_over_its_interval():
    t = np.arange(40) * 0.5
    ep = L.pack_episode(40, t, success=True, n_stages=4, intervals=((8.0, 12.0, 0.4),))
    out = L.episode_labels(ep, L.LabelParams.create(dip_ramp_s=1.0, use_intervals=True))
    factor = np.asarray(out.v_mc) / v_mc(40, 4)
    want = np.ones(40)
    want[t == 8.5] = want[t == 11.5] = 1 - 0.4 * 0.5  # half-way up / down the 1 s ramps
    want[(t >= 9.0) & (t <= 11.0)] = 1 - 0.4  # the flat bottom
    np.testing.assert_allclose(factor, want, rtol=1e-5)
    # A short interval becomes a triangle: [8, 9) with a 1 s ramp peaks half-way.
    np.testing.assert_allclose(L.trapezoid(jnp.array([8.0, 8.5, 9.0]), 8.0, 9.0, 1.0), [0, 1, 0])


def test_takeover_lead_shift_ignore_mask_and_weight_on_hand_made_flags():
    t = np.arange(40) * 0.5  # 0 .. 19.5 s
    flag = np.zeros(40, bool)
    flag[12:16] = True  # takeover on [6.0, 8.0)
    flag[28:30] = True  # takeover on [14.0, 15.0)
    ep = L.pack_episode(40, t, success=True, n_stages=4, takeover=flag)
    p = L.LabelParams.create(lead_s=1.5, ambiguous_s=5.0, use_takeovers=True)
    out = L.episode_labels(ep, p)
    v_bin = np.ones(40)
    v_bin[9:16] = 0  # [6.0 - 1.5, 8.0) = [4.5, 8.0): k = 9 .. 15
    v_bin[25:30] = 0  # [14.0 - 1.5, 15.0) = [12.5, 15.0): k = 25 .. 29
    mask = np.ones(40)
    mask[2:9] = 0  # run-up [6 - 5, 6 - 1.5) = [1.0, 4.5): k = 2 .. 8
    mask[18:25] = 0  # run-up [9.0, 12.5): k = 18 .. 24
    weight = np.where(flag, 0.5, 1.0)
    np.testing.assert_array_equal(out.v_bin, v_bin)
    np.testing.assert_array_equal(out.bin_mask, mask)
    np.testing.assert_array_equal(out.weight, weight)
    # The takeover dips V_mc (trapezoid over [6, 8) with a 1 s ramp: 1, 0.75, 0.5, 0.75 x 0.5).
    factor = np.asarray(out.v_mc)[12:16] / v_mc(40, 4)[12:16]
    np.testing.assert_allclose(factor, [1.0, 0.75, 0.5, 0.75], rtol=1e-5)
    # Switching takeovers off ignores the flag entirely.
    off = L.episode_labels(ep, L.LabelParams.create(use_takeovers=False))
    assert np.all(np.asarray(off.v_bin) == 1) and np.all(np.asarray(off.bin_mask) == 1)


def test_takeover_running_to_the_episode_end_and_from_the_first_frame():
    t = np.arange(20) * 0.5
    flag = np.zeros(20, bool)
    flag[:3] = True
    flag[16:] = True
    ep = L.pack_episode(20, t, success=True, n_stages=4, takeover=flag, duration=10.0)
    out = L.episode_labels(ep, L.LabelParams.create(use_takeovers=True))
    want = np.ones(20)
    want[:3] = 0
    want[13:] = 0  # lead 1.5 s before the onset at 8.0 s
    np.testing.assert_array_equal(out.v_bin, want)
    assert np.all(np.asarray(out.v_mc) <= v_mc(20, 4) + 1e-7)


def test_the_default_labels_read_neither_takeovers_nor_severity():
    # Issue 20's couplings: the paper's headline recipe (paper-main: single-point V_bin, no
    # intervention supervision) gives the same targets whatever takeover flags and severity
    # rows the dataset carries; only paper-hil's interval route and takeovers read them.
    from vfjax.config import get_config

    t = np.arange(40) * 0.5
    flag = (t >= 6.0) & (t < 8.0)
    plain = L.pack_episode(40, t, success=False, n_stages=4, stages_done=2, t_fail=12.0)
    marked = L.pack_episode(
        40, t, success=False, n_stages=4, stages_done=2, t_fail=12.0,
        intervals=((3.0, 5.0, 0.8),), takeover=flag,
    )  # fmt: skip
    main = L.LabelParams.from_config(get_config("paper-main").labels)
    a, b = L.episode_labels(plain, main), L.episode_labels(marked, main)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    hil = L.episode_labels(marked, L.LabelParams.from_config(get_config("paper-hil").labels))
    assert np.all(np.asarray(hil.v_bin)[(t >= 4.5) & (t < 8.0)] == 0)  # lead 1.5 s + segment
    np.testing.assert_array_equal(np.asarray(hil.weight), np.where(flag, 0.5, 1.0))
    dip = np.asarray(hil.v_mc)[8] / v_mc(40, 4, 2)[8]  # t = 4.0 s: the 0.8 interval's bottom
    np.testing.assert_allclose(dip, 1 - 0.8, rtol=1e-5)


def test_the_episode_level_target_is_the_outcome_at_every_real_frame():
    # labels.bin_target=episode (the single-head recipe's auxiliary classifier, Table III):
    # the second head learns the episode's flag, whatever intervals and takeovers say; V_mc,
    # the weights and padding are untouched.
    t = np.arange(40) * 0.5
    flag = (t >= 6.0) & (t < 8.0)
    kw = dict(n_stages=4, intervals=((3.0, 5.0, 0.0),), takeover=flag, length=48)
    fail = L.pack_episode(40, t, success=False, stages_done=2, t_fail=12.0, **kw)
    ok = L.pack_episode(40, t, success=True, **kw)
    for ep, want in ((fail, 0.0), (ok, 1.0)):
        frames = L.LabelParams.create(use_intervals=True, use_takeovers=True)
        episode = L.LabelParams.create(use_intervals=True, use_takeovers=True, episode_bin=True)
        a, b = L.episode_labels(ep, frames), L.episode_labels(ep, episode)
        np.testing.assert_array_equal(np.asarray(b.v_bin), np.r_[np.full(40, want), np.zeros(8)])
        np.testing.assert_array_equal(np.asarray(b.bin_mask), np.r_[np.ones(40), np.zeros(8)])
        np.testing.assert_array_equal(np.asarray(b.v_mc), np.asarray(a.v_mc))
        np.testing.assert_array_equal(np.asarray(b.weight), np.asarray(a.weight))
        assert np.any(np.asarray(a.v_bin)[:40] != want)  # the per-frame target differs


@settings(max_examples=60, deadline=None)
@given(
    flags=st.lists(st.booleans(), min_size=1, max_size=PAD),
    stride=st.sampled_from([0.5, 1 / 3, 0.2]),
)
def test_takeover_targets_match_the_segment_by_segment_transcription(flags, stride):
    n = len(flags)
    t = (np.arange(n) * stride).astype(np.float32)
    ep = L.pack_episode(n, t, success=True, n_stages=4, takeover=np.array(flags), length=PAD)
    out = _jit_labels(ep, L.LabelParams.create(use_takeovers=True))
    v_bin, mask = labels_np.takeover_targets(flags, t.tolist())
    np.testing.assert_array_equal(np.asarray(out.v_bin)[:n], v_bin)
    np.testing.assert_array_equal(np.asarray(out.bin_mask)[:n], mask)
    assert np.all(np.asarray(out.bin_mask)[n:] == 0)
    lab = np.asarray(out.v_mc)
    assert np.all((lab >= 0) & (lab <= 1))


def test_labels_from_an_annotation_row():
    from vfjax.formats.annotations import EpisodeAnnotation, Interval

    t = np.arange(30) * 0.5
    ann = EpisodeAnnotation(
        episode=7,
        outcome="failure",
        stages_done=2,
        t_fail=9.0,
        intervals=(Interval(4.0, 6.0, 0.5), Interval(9.0, 15.0)),
        reason="dropped cube during handover",
    )
    ep = L.inputs_from_annotation(ann, t, 4, length=32)
    single = L.episode_labels(ep, L.LabelParams.create())
    np.testing.assert_array_equal(np.asarray(single.v_bin)[:30], (t < 9.0).astype(np.float32))
    by_interval = L.episode_labels(ep, L.LabelParams.create(use_intervals=True))
    bad = ((t >= 4.0) & (t < 6.0)) | (t >= 9.0)
    np.testing.assert_array_equal(np.asarray(by_interval.v_bin)[:30], (~bad).astype(np.float32))
    # The severity-0.5 dip at 5 s on the interval route; the single point reads no interval.
    assert np.asarray(by_interval.v_mc)[10] < v_mc(30, 4, 2)[10]
    np.testing.assert_allclose(np.asarray(single.v_mc)[:30], v_mc(30, 4, 2), rtol=1e-6)
    with pytest.raises(ValueError, match="episode 3 failed but has no completed-stage count"):
        L.inputs_from_annotation(EpisodeAnnotation(episode=3, outcome="failure"), t, 4)
