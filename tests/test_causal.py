"""CausalResample on the built-in tasks: phases, graphs, partitions, validation, coherence, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from raw_state import arm_object_contacts

from rocoda_torch.causal.phases import debounce, gripper_phases, segment
from rocoda_torch.causal.validate import CounterfactualValidator
from rocoda_torch.episodes import EpisodeSet
from rocoda_torch.sim.boundary import make_env
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.transforms import CausalResample

P = frozenset


@pytest.fixture(scope="module")
def stack():
    demos, _ = collect_expert_demos("stack_three", 8, seed=1, cameras=())
    return demos


@pytest.fixture(scope="module")
def stack_cr(stack):
    return CausalResample(num_per_episode=2).prepare(stack)


@pytest.fixture(scope="module")
def stack_cf(stack, stack_cr):
    return stack_cr.generate(stack, seed=5)


# ---- phases ------------------------------------------------------------------------------------------
def test_debounce_ignores_gripper_jitter():
    closed = np.array([0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0], dtype=bool)
    smooth = debounce(closed, 3)
    assert smooth.tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0]
    assert gripper_phases(closed, 3).bounds == (0, 7, 15, 19)


def test_phases_per_arm_and_mismatched_demos_are_reported(stack):
    table = segment(stack)
    assert table.counts == {"robot0": 5} and table.comparable == stack.names
    # A demo whose gripper closes once more is left out, and the report says why.
    odd = stack[0]
    odd.datagen.gripper_action = odd.datagen.gripper_action.copy()
    saved = odd.datagen.gripper_action.copy()
    try:
        odd.datagen.gripper_action[5:11] = 1.0  # a grasp of nothing while approaching: two more phases
        table = segment(stack)
        assert odd.name in table.excluded and odd.name not in table.comparable
        assert "robot0=7" in table.excluded[odd.name] and "robot0=5" in table.excluded[odd.name]
    finally:
        odd.datagen.gripper_action = saved


# ---- graphs and partitions ---------------------------------------------------------------------------
def test_stack_three_partitions_match_expectation(stack_cr):
    g = stack_cr.graphs
    assert g.partitions((0,)) == [P({"robot0", "cube_green"}), P({"cube_red"}), P({"cube_blue"})]
    expected_resampled = {
        0: {P({"cube_red"}), P({"cube_blue"})},  # approaching green: red and blue do not matter
        1: {P({"cube_blue"})},  # carrying green to red
        2: {P({"cube_red", "cube_green"})},  # approaching blue: the finished pair moves as one
        3: set(),  # carrying blue onto the pair: everything matters
        4: {P({"cube_red", "cube_green", "cube_blue"})},  # retreating from the tower
    }
    for k, parts in expected_resampled.items():
        assert set(g.resampleable([(k,)])) == parts, k


def test_window_across_a_boundary_only_resamples_what_is_independent_on_both_sides(stack_cr):
    assert stack_cr.graphs.resampleable([(0,), (1,)]) == [P({"cube_blue"})]


def test_pick_place_partitions_with_distractors():
    demos, _ = collect_expert_demos("pick_place", 5, seed=2, cameras=(), task_config={"num_distractors": 3})
    g = CausalResample().prepare(demos).graphs
    distractors = {"ketchup", "milk", "butter", "cream_cheese", "alphabet_soup"}
    for k in (0, 1):
        assert set(g.resampleable([(k,)])) == {P({d}) for d in distractors}
        assert P({"robot0", "tomato_sauce"}) in g.partitions((k,))
    # After the release the sauce lies in the basket, independent of the retreating arm.
    assert set(g.resampleable([(2,)])) == {P({d}) for d in distractors} | {P({"tomato_sauce"})}


def test_paper_transport_partitions_of_two_arms():
    demos, _ = collect_expert_demos("transport", 5, seed=3, cameras=())
    g = CausalResample().prepare(demos).graphs
    # robot0 lifting the lid off while robot1 takes the cube: the hammer under the lid is free.
    assert set(g.partitions((0, 0))) == {P({"robot0", "lid"}), P({"robot1", "cube"}), P({"hammer"})}
    assert g.resampleable([(0, 0)]) == [P({"hammer"})]
    # robot0 at the hammer, robot1 still on the cube: the lid set down on the table is free.
    assert g.resampleable([(2, 1)]) == [P({"lid"})]
    # The handover joins both arms and the hammer; the placed cube and the lid are free.
    assert P({"robot0", "robot1", "hammer"}) in g.partitions((3, 3))
    assert set(g.resampleable([(3, 3)])) == {P({"cube"}), P({"lid"})}


def test_transport_joint_graph_of_two_arms():
    demos, _ = collect_expert_demos("transport_handover", 5, seed=3, cameras=())
    cr = CausalResample().prepare(demos)
    g = cr.graphs
    assert cr.phase_table.counts == {"robot0": 3, "robot1": 5}
    # Before the handover each arm has its own object: two partitions, both with an arm, nothing to resample.
    assert set(g.partitions((0, 0))) == {P({"robot0", "hammer"}), P({"robot1", "cube"})}
    assert g.resampleable([(0, 0)]) == []
    # The handover joins both arms and the hammer; the cube, already in its bin, is free.
    assert P({"robot0", "robot1", "hammer"}) in g.partitions((1, 2))
    assert g.resampleable([(1, 2)]) == [P({"cube"})]
    # A = (A1 or A2) or (A1 or A2)^T is symmetric and holds each arm's own graph.
    A = g.joint((1, 2))
    assert np.array_equal(A, A.T)
    assert np.all(A >= g.adjacency["robot0"][1]) and np.all(A >= g.adjacency["robot1"][2])


def _with_a_bumped_pair(stack, name: str, phase: int = 2):
    """The demos with one of them changed: in the middle of `phase` (reaching for blue) the finished pair
    (green on red) is moved against the gripper's finger for a few steps, as if the arm brushed it."""
    env = make_env(stack)
    scene = env.scene
    table = segment(stack)
    episodes = []
    for ep in stack:
        if ep.name != name:
            episodes.append(ep)
            continue
        states = ep.states.copy()
        s, e = table.phases[name]["robot0"].span(phase)
        finger = scene.body_geoms(scene.arm_specs["robot0"].finger_bodies[0])[0]
        green = 1 + scene.object_qpos_slice("cube_green").start
        red = 1 + scene.object_qpos_slice("cube_red").start
        for t in range((s + e) // 2, (s + e) // 2 + 4):
            scene.set_state(states[t])
            shift = scene.data.geom_xpos[finger] - states[t, green : green + 3]
            for col in (green, red):
                states[t, col : col + 3] += shift
        episodes.append(dataclasses.replace(ep, states=states))
    return EpisodeSet(episodes, stack.meta)


def test_one_demo_touching_a_partition_keeps_it_only_in_that_demo(stack):
    """Graphs are each demo's own: the one demo whose arm touched the pair keeps its pair (and gives it to
    no other), while every other demo's pair is still resampled in that phase."""
    bumped = stack.names[3]
    demos = _with_a_bumped_pair(stack, bumped)
    cr = CausalResample(num_per_episode=2).prepare(demos)
    g, pair = cr.graphs, P({"cube_red", "cube_green"})
    assert g.resampleable([(2,)]) == []  # the union over the demos: dependent somewhere
    assert g.resampleable([(2,)], bumped) == []
    assert all(g.resampleable([(2,)], n) == [pair] for n in demos.names if n != bumped)
    assert "cube_green (1 of 8 demos)" in g.describe()
    out, _ = cr.generate(demos, seed=3)
    table = cr.phase_table
    scene = make_env(demos).scene
    pair_cols = np.concatenate([1 + np.arange(7) + scene.object_qpos_slice(o).start for o in sorted(pair)])
    given = 0
    for ep in out:
        src = demos[ep.provenance.source_demo]
        s, e = table.phases[src.name]["robot0"].span(2)
        in_phase = [
            a for a in ep.provenance.params["assignments"] if set(a["partition"]) == pair and a["start"] < e
        ]
        in_phase = [a for a in in_phase if a["end"] > s]
        if src.name == bumped:
            assert in_phase == []
            assert np.array_equal(ep.states[s:e][:, pair_cols], src.states[s:e][:, pair_cols])
        else:
            given += len(in_phase)
            assert all(a["donor"] != bumped for a in in_phase)
    assert given >= len(demos) - 1  # the other demos' pairs were resampled in that phase


def test_declared_spec_round_trips_and_bad_specs_fail_at_construction(stack, stack_cr):
    spec = stack_cr.graphs.to_spec()
    declared = CausalResample(spec).prepare(stack).graphs
    for k in range(5):
        assert declared.partitions((k,)) == stack_cr.graphs.partitions((k,))
    bad_entity = {"robot0": [[["robot0", "cube_purple"]]] * 5}
    with pytest.raises(ValueError, match=r"robot0 phase 0: unknown entities \['cube_purple'\]"):
        CausalResample(bad_entity).prepare(stack)
    no_arm = {"robot0": [[["cube_red", "cube_green"]]] + [[["robot0"]]] * 4}
    with pytest.raises(ValueError, match="robot0 phase 0: no group holds the arm 'robot0'"):
        CausalResample(no_arm).prepare(stack)
    with pytest.raises(ValueError, match="3 phases given, the data has 5"):
        CausalResample({"robot0": [[["robot0"]]] * 3}).prepare(stack)
    with pytest.raises(ValueError, match=r"unknown phases \[7\]"):
        CausalResample({"robot0": {**{k: [["robot0"]] for k in range(5)}, 7: [["robot0"]]}}).prepare(stack)
    with pytest.raises(ValueError, match="unknown arms"):
        CausalResample({"robot0": [[["robot0"]]] * 5, "robot9": []}).prepare(stack)


# ---- counterfactuals -------------------------------------------------------------------------------------
def _arm_columns(env: TaskEnv, *, fingers: bool = True) -> np.ndarray:
    m = env.model
    cols = []
    for ctrl in env.controllers.values():
        cols += (1 + ctrl.qpos_idx).tolist() + (1 + m.nq + ctrl.dof_idx).tolist()
    if fingers:
        cols += _finger_columns(env).tolist()
    return np.array(cols)


def _finger_columns(env: TaskEnv) -> np.ndarray:
    m = env.model
    cols = []
    for ctrl in env.controllers.values():
        cols += (1 + ctrl.finger_qpos_idx).tolist()
        cols += (1 + m.nq + np.array([m.jnt_dofadr[j] for j in _finger_joints(env, ctrl)])).tolist()
    return np.array(cols)


def _finger_joints(env, ctrl):
    m = env.model
    return [j for j in range(m.njnt) if m.jnt_qposadr[j] in set(ctrl.finger_qpos_idx.tolist())]


def test_every_counterfactual_validates_and_keeps_the_arm_bit_identical(stack, stack_cf):
    out, stats = stack_cf
    assert len(out) == 2 * len(stack)
    env = make_env(stack)
    validator = CounterfactualValidator(env.scene)
    index = {e.name: i for i, e in enumerate(env.scene.entities)}
    joint_cols, finger_cols = _arm_columns(env, fingers=False), _finger_columns(env)
    changed = 0
    for ep in out:
        src = stack[ep.provenance.source_demo]
        assert np.array_equal(ep.states[:, joint_cols], src.states[:, joint_cols])
        assert np.array_equal(ep.actions, src.actions)
        # Finger openings differ only where the gripper factorisation took them from a donor.
        swapped = np.zeros(len(ep), dtype=bool)
        for a in ep.provenance.params["gripper_assignments"]:
            swapped[a["start"] : a["end"]] = True
        assert np.array_equal(ep.states[~swapped][:, finger_cols], src.states[~swapped][:, finger_cols])
        for k, a in enumerate(ep.provenance.params["assignments"]):
            labels = np.full(len(env.scene.entities) + 1, -1)
            for e in a["partition"]:
                labels[index[e]] = k
            for t in range(a["start"], a["end"]):
                assert validator.contacts_ok(ep.states[t], labels).ok
        changed += not np.array_equal(ep.states, src.states)
    assert changed == len(out)  # every counterfactual differs from its source
    rows = stats.table(("robot0",))
    assert {r["phases"]["robot0"] for r in rows} == {0, 1, 2, 4}
    assert all(0.0 <= r["rejection_rate"] < 1.0 for r in rows)


def test_resampled_objects_do_not_jump_inside_a_phase(stack, stack_cf):
    out, _ = stack_cf
    for ep in out:
        src = stack[ep.provenance.source_demo]
        for a in ep.provenance.params["assignments"]:
            donor = stack[a["donor"]]
            for name in a["partition"]:
                path = ep.datagen.object_poses[name][a["start"] : a["end"], :3, 3]
                step = np.linalg.norm(np.diff(path, axis=0), axis=1).max(initial=0.0)
                donor_step = np.linalg.norm(
                    np.diff(donor.datagen.object_poses[name][:, :3, 3], axis=0), axis=1
                )
                assert step <= donor_step.max() + 1e-9, (ep.name, name)
                assert step < 0.03
        assert ep.provenance.source_demo == src.name


def test_nothing_the_source_arm_touches_is_taken_out_of_its_hand(stack, stack_cf):
    """A phase that begins at a release starts while the fingers still close on the cube: at every step
    of every counterfactual, episode and online window alike, each cube the source's arm touches is touched
    by the counterfactual's arm too, and the release is then where the source's is (contacts from plain
    MuJoCo calls)."""
    import mujoco

    out, _ = stack_cf
    env = make_env(stack)
    m, d = env.model, mujoco.MjData(env.model)
    ctrl = env.controllers["robot0"]
    root = m.body_rootid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ctrl.spec.hand)]
    held_steps = 0
    for ep in out:
        src = np.asarray(stack[ep.provenance.source_demo].states)
        for t, state in enumerate(np.asarray(ep.states)):
            held = {b for _, b in arm_object_contacts(m, d, src[t], root)}
            assert held <= {b for _, b in arm_object_contacts(m, d, state, root)}, (ep.name, t)
            held_steps += bool(held)
    assert held_steps > len(out) * 40  # each episode holds its two cubes for tens of steps
    # Online windows from the first opening command on (the phase after it; the first frames still hold
    # the green cube): every frame keeps what the source's arm holds, and the pair is still resampled in
    # windows that start once the fingers are off it.
    cr = CausalResample(mode="online").prepare(stack)
    demo = stack[0]
    closed = demo.actions[:, -1] > 0
    release = int(np.flatnonzero(closed[:-1] & ~closed[1:])[0]) + 1
    assert arm_object_contacts(m, d, np.asarray(demo.states)[release], root)
    later = list(range(release + 12, release + 16))
    assert any(
        not np.array_equal(cr.sample(demo.name, later, seed=0, epoch=0, index=k), demo.states[later])
        for k in range(6)
    )
    frames = list(range(release, release + 4))
    for k in range(6):
        states = cr.sample(demo.name, frames, seed=0, epoch=0, index=k)
        for f, state in zip(frames, states, strict=True):
            held = {b for _, b in arm_object_contacts(m, d, np.asarray(demo.states)[f], root)}
            assert held <= {b for _, b in arm_object_contacts(m, d, state, root)}, (k, f)


SUBTASK_OF_PHASE = {0: "grasp_green", 1: "stack_green", 2: "grasp_blue"}


def _subtask_kept(env, source, states, k, table) -> bool:
    """Replay the source's actions of phase k (and the few steps its signal needs) from a counterfactual
    state at the phase's start; the phase's subtask must still be achieved."""
    s, _ = table.phases[source.name]["robot0"].span(k)
    signal = SUBTASK_OF_PHASE[k]
    on = np.flatnonzero(source.datagen.subtask_term_signals[signal][s:]) + s
    end = int(on[0]) + 3
    env.set_state(states[s])
    for a in source.actions[s:end]:
        env.step(a)
    return env.signals()[signal]


def test_bad_spec_breaks_the_subtask_and_the_right_one_keeps_it(stack, stack_cr):
    env = make_env(stack)
    table = stack_cr.phase_table
    # The source itself, replayed, achieves every subtask (deterministic physics).
    for src in stack:
        assert all(_subtask_kept(env, src, src.states, k, table) for k in SUBTASK_OF_PHASE)
    good, _ = stack_cr.generate(stack, seed=11)
    kept = [
        _subtask_kept(env, stack[ep.provenance.source_demo], ep.states, k, table)
        for ep in good
        for k in (0, 1, 2)
    ]
    assert np.mean(kept) >= 0.9
    # Declaring the grasp target green independent while the arm reaches for it is caught by re-execution.
    spec = stack_cr.graphs.to_spec()
    assert CausalResample(spec).prepare(stack).bound.contradictions == []  # the inferred graph, declared
    spec["robot0"][0] = [["robot0"], ["cube_green"]]
    with pytest.warns(UserWarning, match="robot0 phase 0: the demos show robot0 in contact with cube_green"):
        bad = CausalResample(spec, num_per_episode=2).prepare(stack)
    assert len(bad.bound.contradictions) == 1
    cf, _ = bad.generate(stack, seed=11)
    moved = [
        ep
        for ep in cf
        if any("cube_green" in a["partition"] for a in ep.provenance.params["assignments"] if a["start"] == 0)
    ]
    assert len(moved) >= len(cf) // 2
    broken = [not _subtask_kept(env, stack[ep.provenance.source_demo], ep.states, 0, table) for ep in moved]
    assert np.mean(broken) >= 0.9


def test_same_seed_same_counterfactuals_in_any_number_of_processes(stack, stack_cr, stack_cf):
    serial, _ = stack_cf
    parallel, _ = stack_cr.generate(stack, seed=5, num_workers=2)
    assert [e.name for e in serial] == [e.name for e in parallel]
    for a, b in zip(serial, parallel, strict=True):
        assert np.array_equal(a.states, b.states)
        assert a.provenance.params == b.provenance.params
    other, _ = stack_cr.generate(stack, seed=6)
    assert any(not np.array_equal(a.states, b.states) for a, b in zip(serial, other, strict=True))


def test_online_windows_are_seeded_validated_and_coherent(stack):
    a = CausalResample(mode="online").prepare(stack)
    b = CausalResample(mode="online").prepare(stack)  # a separate binding, as in another worker
    assert a.stage == "online"
    frames = [20, 21, 22, 23]
    w1 = a.sample("demo_2", frames, seed=0, epoch=1, index=9)
    w2 = b.sample("demo_2", frames, seed=0, epoch=1, index=9)
    assert np.array_equal(w1, w2)
    draws = [a.sample("demo_2", frames, seed=0, epoch=e, index=9) for e in range(6)]
    assert any(not np.array_equal(draws[0], d) for d in draws[1:])
    env = make_env(stack)
    red = env.scene.object_qpos_slice("cube_red")
    for w in draws:
        path = w[:, 1 + red.start : 1 + red.start + 3]
        assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() < 0.01  # red rests: no jumps in the stack


def test_donors_per_source_bounds_where_partitions_come_from(stack):
    """With `donors_per_source=2`, every resampled cube in every counterfactual sits where one of the
    source's two donors had it (checked against the recorded demos' states, not the sampler's
    bookkeeping); the two sets agree between bindings; and the settles an online draw can need shrink to
    2 donors per (source, segment, partition)."""
    limited = CausalResample(num_per_episode=2, donors_per_source=2)
    out, _ = limited.generate(stack, seed=3)
    sampler = limited.bound.sampler
    again = CausalResample(num_per_episode=2, donors_per_source=2).prepare(stack).bound.sampler
    env = make_env(stack)
    cubes = {c: env.scene.object_qpos_slice(c) for c in ("cube_red", "cube_blue")}
    moved_somewhere = 0
    for ep in out:
        source = ep.name.rsplit("_cf", 1)[0]
        donors = sampler.donors(source)
        assert len(donors) == 2 and source not in donors and donors == again.donors(source)
        src = np.asarray(stack[source].states)
        states = np.asarray(ep.states)
        for sl in cubes.values():
            cols = slice(1 + sl.start, 1 + sl.start + 3)
            for t in np.flatnonzero(np.abs(states[:, cols] - src[:, cols]).max(1) > 1e-9):
                owners = [
                    n
                    for n in stack.names
                    if np.abs(np.asarray(stack[n].states)[:, cols] - states[t, cols]).max(1).min() < 1e-9
                ]
                assert owners and set(owners) <= set(donors), (ep.name, t, owners, donors)
                moved_somewhere += 1
    assert moved_somewhere > 0
    every = CausalResample(num_per_episode=2).prepare(stack).bound.sampler
    assert len(sampler.settle_keys()) * (len(stack) - 1) == len(every.settle_keys()) * 2
    assert "donors_per_source" not in CausalResample().config()  # caches made before stay valid
    with pytest.raises(ValueError, match="donors_per_source must be a positive integer or None, got 0"):
        CausalResample(donors_per_source=0)


@pytest.mark.parametrize("openings", ["range", "any_phase"])
def test_gripper_openings_from_other_phases_change_only_free_fingers(stack, openings):
    """With finger openings from any phase (or from open to fully closed): fingers change only at steps
    where the arm touches no cube, held still there, to openings the demos recorded (any_phase) or down to
    closed beyond anything recorded (range); the arm joints and actions stay the source's, and the new
    opening gives the arm no cube contact. Contacts from plain MuJoCo calls."""
    import mujoco

    out, _ = CausalResample(num_per_episode=1, gripper_openings=openings).generate(stack, seed=4)
    env = make_env(stack)
    m, d = env.model, mujoco.MjData(env.model)
    ctrl = env.controllers["robot0"]
    q = 1 + ctrl.finger_qpos_idx
    v = 1 + m.nq + np.array([m.jnt_dofadr[j] for j in _finger_joints(env, ctrl)])
    joints = _arm_columns(env, fingers=False)
    root = m.body_rootid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ctrl.spec.hand)]
    recorded = np.concatenate([np.asarray(e.states)[:, q] for e in stack])
    openings_seen = []
    for ep in out:
        src = np.asarray(stack[ep.provenance.source_demo].states)
        states = np.asarray(ep.states)
        assert np.array_equal(states[:, joints], src[:, joints]) and np.array_equal(
            ep.actions, stack[ep.provenance.source_demo].actions
        )
        for t in np.flatnonzero(np.abs(states[:, q] - src[:, q]).max(1) > 1e-9):
            assert not arm_object_contacts(m, d, src[t], root)  # the source's arm touched no cube here
            assert not arm_object_contacts(m, d, states[t], root)
            assert np.all(states[t, v] == 0.0)
            openings_seen.append(states[t, q])
    seen = np.array(openings_seen)
    assert len(seen) > 0
    gap = np.abs(seen).sum(1)  # the built-in Panda's fingers are both 0 closed, 0.04 open
    if openings == "range":
        assert gap.min() < np.abs(recorded).sum(1).min() - 0.005  # closer to shut than any demo's grip
    else:
        assert all(np.abs(recorded - o).max(1).min() < 1e-12 for o in seen)  # each a recorded opening
        assert gap.min() < np.abs(recorded[: len(stack[0])]).sum(1).max() - 0.02  # a grip, not open
    assert CausalResample(gripper_openings=openings).config()["gripper_openings"] == openings
    assert "gripper_openings" not in CausalResample().config()  # caches made before stay valid
    with pytest.raises(ValueError, match="gripper_openings must be one of"):
        CausalResample(gripper_openings="closed")


def test_online_windows_take_a_held_still_opening_over_every_frame_or_none(stack):
    """Online draws with `gripper_openings="range"`: an item's fingers are the source's, or one drawn
    opening at every frame of it (never a jump inside a frame stack), at rest, with the arm unmoved."""
    online = CausalResample(mode="online", gripper_openings="range").prepare(stack)
    env = make_env(stack)
    ctrl = env.controllers["robot0"]
    q = 1 + ctrl.finger_qpos_idx
    v = 1 + env.model.nq + np.array([env.model.jnt_dofadr[j] for j in _finger_joints(env, ctrl)])
    joints = _arm_columns(env, fingers=False)
    src = np.asarray(stack["demo_1"].states)
    changed = 0
    for index in range(30):
        frames = [3 + index, 4 + index, 5 + index]  # the approach to the first cube
        w = online.sample("demo_1", frames, seed=0, epoch=0, index=index)
        assert np.array_equal(w[:, joints], src[frames][:, joints])
        if not np.array_equal(w[:, q], src[frames][:, q]):
            changed += 1
            assert np.all(w[:, q] == w[0, q]) and np.all(w[:, v] == 0.0)  # one opening, every frame, at rest
    assert changed > 0
