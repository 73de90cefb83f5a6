"""Coherent training windows over counterfactuals: no served frame stack or action chunk spans a cut where
a resampled object would teleport, and online draws hold at every state their action chunk covers.
Checked from the states alone, with plain MuJoCo calls."""

from __future__ import annotations

import itertools
import json

import mujoco
import numpy as np
import pytest
from raw_state import acted_on

from rocoda_torch.causal.output import REACH_KEY, SEGMENT_KEY
from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.io import read_robomimic, write_robomimic
from rocoda_torch.sim.boundary import make_env
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample

OBS, ACT = 3, 8
CHUNK = 16  # the online test's action chunk (ACT and DiffusionPolicy use 16-100)


@pytest.fixture(scope="module")
def stack():
    demos, _ = collect_expert_demos("stack_three", 6, seed=2, cameras=())
    return demos


@pytest.fixture(scope="module")
def env(stack):
    return make_env(stack)


def object_positions(env, states: np.ndarray) -> np.ndarray:
    """(T, n_objects, 3) read straight from the free joints' qpos."""
    s = np.atleast_2d(states)
    return np.stack([s[:, 1 + env.scene.object_qpos_slice(o).start :][:, :3] for o in env.objects], axis=1)


def largest_recorded_step(env, episodes) -> float:
    """The furthest any object moves in one control step in the source demos: a bound no real motion
    breaks."""
    return max(
        float(np.linalg.norm(np.diff(object_positions(env, e.states), axis=0), axis=-1).max())
        for e in episodes
    )


def in_segment(steps: np.ndarray, ids: np.ndarray, t: int) -> np.ndarray:
    """Which of `steps` lie in the episode and in step t's segment."""
    inside = (steps >= 0) & (steps < len(ids))
    return inside & (ids[np.clip(steps, 0, len(ids) - 1)] == ids[t])


def test_episode_counterfactuals_record_their_cuts_and_windows_respect_them(stack, env, tmp_path):
    """Without a lead, every frame stack and action chunk stops at a cut (with one, the default in a
    Dataset, only the frame stacks do: see the lead's test below)."""
    bound = largest_recorded_step(env, stack)
    ds = AugmentedDemoDataset(
        stack,
        [CausalResample(num_per_episode=2, lead=0)],
        cameras=[],
        obs_horizon=OBS,
        action_horizon=ACT,
        cache_dir=tmp_path,
        progress=False,
    )
    cfs = [e for e in ds.episodes if e.provenance.augmentation == "CausalResample"]
    assert cfs and all(SEGMENT_KEY in e.extras for e in cfs)
    # The cuts are real: in some counterfactual an object jumps further than any recorded step at a cut,
    # and never inside a segment.
    jumps_at_cuts = 0
    for e in cfs:
        ids = np.asarray(e.extras[SEGMENT_KEY])
        steps = np.linalg.norm(np.diff(object_positions(env, e.states), axis=0), axis=-1).max(axis=1)
        inside = ids[1:] == ids[:-1]
        assert np.all(steps[inside] <= bound + 1e-9), e.name
        jumps_at_cuts += int(np.any(steps[~inside] > bound))
    assert jumps_at_cuts > 0
    # Every window: consecutive served frames move no object further than the bound, and the pad masks
    # mark every frame and action step that the cut left out.
    for i in range(len(ds)):
        w = ds.index.window(i)
        ep = ds.episodes[w.episode]
        ids = np.asarray(ep.extras[SEGMENT_KEY]) if SEGMENT_KEY in ep.extras else np.zeros(len(ep), int)
        frames = object_positions(env, ds.item_states(i))
        assert np.all(np.linalg.norm(np.diff(frames, axis=0), axis=-1) <= bound + 1e-9), (ep.name, w.t)
        raw_obs = np.arange(w.t - OBS + 1, w.t + 1)
        raw_act = np.arange(w.t, w.t + ACT)
        assert np.array_equal(w.obs_is_pad, ~in_segment(raw_obs, ids, w.t))
        assert np.array_equal(w.action_is_pad, ~in_segment(raw_act, ids, w.t))
    # Other tools read the cuts from the file.
    path = tmp_path / "written.hdf5"
    write_robomimic(ds.episodes, path)
    back = read_robomimic(path)
    assert np.array_equal(back[cfs[0].name].extras[SEGMENT_KEY], cfs[0].extras[SEGMENT_KEY])


def touches_arm(
    model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray, bodies: set[int], arm: set[int]
):
    data.qpos[:] = state[1 : 1 + model.nq]
    mujoco.mj_forward(model, data)
    for c in data.contact[: data.ncon]:
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if c.dist < 0 and ((b1 in bodies and b2 in arm) or (b2 in bodies and b1 in arm)):
            return True
    return False


def test_online_draws_hold_through_the_action_chunk(stack, env):
    transform = CausalResample(mode="online").prepare(stack)
    model = env.model
    data = mujoco.MjData(model)
    arm = {b for b in range(model.nbody) if model.body(b).name.startswith("robot0_")}
    body_of = {o: {model.body(o).id} for o in env.objects}
    caught = 0
    for index in range(1000):
        ep = stack[index % len(stack)]
        t = 5 + (7 * index) % (len(ep) - CHUNK - 6)
        frames = np.arange(t - OBS + 1, t + 1)
        source = np.asarray(ep.states)
        kw = {"seed": 0, "epoch": 0, "index": index}
        full = transform.draw(ep.name, frames, through=t + CHUNK - 1, **kw)
        rows, states = full.covered
        assert np.array_equal(rows, np.arange(frames[0], t + CHUNK))
        moved = [o for o in env.objects if any(o in a.partition for a in full.assignments)]
        bodies = set().union(*(body_of[o] for o in moved)) if moved else set()
        assert not any(touches_arm(model, data, s, bodies, arm) for s in states), (ep.name, t)
        # The draw that only looked at the frames: its objects may sit where the arm goes next.
        shown = transform.draw(ep.name, frames, **kw)
        if shown.assignments:
            swapped = source[rows[0] : rows[-1] + 1].copy()
            for a in shown.assignments:
                for o in a.partition:
                    sl = slice(
                        1 + env.scene.object_qpos_slice(o).start, 1 + env.scene.object_qpos_slice(o).stop
                    )
                    swapped[:, sl] = shown.states[-1, sl]  # the shown pose, held through the chunk
            obj = set().union(*(body_of[o] for a in shown.assignments for o in a.partition))
            if any(touches_arm(model, data, s, obj, arm) for s in swapped[OBS:]):
                caught += 1
    # Draws that would have put an object in the arm's way inside the chunk exist, and the chunk-wide
    # validation above never let one through.
    assert caught > 0


def test_coda_baseline_resamples_every_step_without_a_physics_check(stack, env):
    coda = CausalResample(num_per_episode=1, validate=False, coherent=False)
    out, stats = coda.generate(stack, seed=0)
    assert sum(stats.rejected.values()) == 0 and sum(stats.accepted.values()) > 0
    model = env.model
    data = mujoco.MjData(model)
    bound = largest_recorded_step(env, stack)

    def deep(states) -> int:
        n = 0
        for state in states:
            data.qpos[:] = state[1 : 1 + model.nq]
            mujoco.mj_forward(model, data)
            n += any(-c.dist > 3e-3 for c in data.contact[: data.ncon])
        return n

    sunk = sunk_in_sources = jumps = 0
    arm_q = [model.jnt_qposadr[j] for j in range(model.njnt) if model.joint(j).name.startswith("robot0_")]
    for ep in out:
        src = np.asarray(stack[ep.provenance.source_demo].states)
        assert np.array_equal(ep.states[:, 1 + np.array(arm_q)], src[:, 1 + np.array(arm_q)])
        jumps += int(
            np.sum(np.linalg.norm(np.diff(object_positions(env, ep.states), axis=0), axis=-1) > bound)
        )
        sunk += deep(ep.states)
        sunk_in_sources += deep(src)
        # Its segments say what it is: cut nearly everywhere.
        assert len(np.unique(ep.extras[SEGMENT_KEY])) > len(ep) // 4
    assert sunk > sunk_in_sources and jumps > 0  # what the validated, coherent CausalResample never serves


def test_coda_online_items_draw_only_their_frames(stack):
    # Each step is its own counterfactual in CoDA: the action chunk's steps say nothing about the frames.
    coda = CausalResample(mode="online", validate=False, coherent=False).prepare(stack)
    changed = 0
    for index in range(20):
        ep = stack[index % len(stack)]
        t = 10 + index
        kw = {"seed": 0, "epoch": 0, "index": index}
        chunk = coda.draw(ep.name, [t - 1, t], through=t + 19, **kw)
        shown = coda.draw(ep.name, [t - 1, t], **kw)
        assert chunk.covered is None
        assert np.array_equal(chunk.states, shown.states)
        changed += not np.array_equal(chunk.states, np.asarray(ep.states)[[t - 1, t]])
    assert changed > 0


def test_settle_verdicts_computed_once_travel_to_workers_and_change_no_draw(stack):
    import pickle

    warm = CausalResample(mode="online").prepare(stack).warm_up()
    keys = warm.bound.sampler.settle_keys()
    assert len(warm._settles) == len(keys) > 0
    copy = pickle.loads(pickle.dumps(warm))  # as a spawned DataLoader worker receives it
    assert copy._bound is None and len(copy._settles) == len(keys)
    copy.prepare(stack)
    assert len(copy.bound.sampler._settle_cache) == len(keys)  # nothing to settle again
    cold = CausalResample(mode="online").prepare(stack)
    for index in range(40):
        ep = stack[index % len(stack)]
        t = 10 + index % (len(ep) - 30)
        kw = {"seed": 3, "epoch": 1, "index": index, "through": t + 9}
        assert np.array_equal(copy.sample(ep.name, [t - 1, t], **kw), cold.sample(ep.name, [t - 1, t], **kw))
    copy.prepare(_fewer(stack))
    assert len(copy._settles) == 0  # verdicts of another dataset do not carry over


def test_settle_verdicts_split_over_worker_processes_equal_this_process(stack):
    serial = CausalResample(mode="online").prepare(stack).warm_up()
    split = CausalResample(mode="online").prepare(stack).warm_up(num_workers=2, min_parallel=1)
    assert len(split._settles) == len(serial.bound.sampler.settle_keys())
    assert split._settles == serial._settles  # every verdict, reason and detail alike
    assert any(not v.ok for v in split._settles.values())  # some donors do fail to settle here
    kept = dict(split._settles)
    assert split.warm_up(num_workers=2, min_parallel=1)._settles == kept  # nothing left to settle


def test_settle_verdicts_kept_beside_the_episode_cache_for_the_next_dataset(stack, tmp_path):
    kw = {"cameras": [], "obs_horizon": OBS, "action_horizon": ACT, "cache_dir": tmp_path, "progress": False}
    first = AugmentedDemoDataset(stack, [CausalResample(mode="online")], **kw)
    (kept,) = tmp_path.glob("*/settles_*.json")
    assert len(json.loads(kept.read_text())["verdicts"]) == len(first.online[0]._settles) > 0
    stamp = kept.stat().st_mtime_ns
    second = AugmentedDemoDataset(stack, [CausalResample(mode="online")], **kw)
    assert second.online[0]._settles == first.online[0]._settles
    assert kept.stat().st_mtime_ns == stamp  # read back whole: nothing left to settle, nothing rewritten
    AugmentedDemoDataset(stack, [CausalResample(mode="online", settle_tol=2e-3)], **kw)
    assert len(list(tmp_path.glob("*/settles_*.json"))) == 2  # another configuration, its own verdicts
    kept.write_text('{"config": ')  # a damaged file: named, ignored, settled again and rewritten
    with pytest.warns(UserWarning, match=kept.name):
        third = AugmentedDemoDataset(stack, [CausalResample(mode="online")], **kw)
    assert third.online[0]._settles == first.online[0]._settles
    assert len(json.loads(kept.read_text())["verdicts"]) == len(first.online[0]._settles)


def _fewer(episodes):
    from rocoda_torch.episodes import EpisodeSet

    return EpisodeSet(list(episodes)[:-1], episodes.meta)


def test_online_items_never_show_an_object_teleport(stack, env):
    bound = largest_recorded_step(env, stack)
    ds = AugmentedDemoDataset(
        stack,
        [CausalResample(mode="online")],
        cameras=[],
        obs_horizon=OBS,
        action_horizon=ACT,
        progress=False,
    )
    assert len(ds.online[0]._settles) == len(ds.online[0].bound.sampler.settle_keys())
    changed = 0
    for i in range(0, len(ds), 3):
        states = ds.item_states(i)
        steps = np.linalg.norm(np.diff(object_positions(env, states), axis=0), axis=-1)
        assert np.all(steps <= bound + 1e-9), i
        w = ds.index.window(i)
        changed += not np.array_equal(states, np.asarray(ds.episodes[w.episode].states)[w.obs_frames])
    assert changed > len(ds) // 6  # most items are counterfactuals, and none of them jumps


def test_a_lead_gives_the_scene_back_before_the_arm_acts_and_chunks_hold_the_grasps(stack, env, tmp_path):
    """Without a lead, a cube resampled while the arm reaches for another gives way to the source's at the
    grasp's first step: the episode is cut there and no counterfactual item's chunk holds a grasp. With
    lead = chunk - 1, no cube is taken from a donor at a step when, then or in the `lead` steps after,
    the source's arm or what it holds touches it, or will touch it later in the same gripper phase
    (phases from the recorded gripper commands, contacts from plain MuJoCo); every served item's chunk
    stops before anything it shows from a donor matters to the arm, which lets chunks run past the cuts;
    and the counterfactual items' chunks hold grasps, and are cut short, about as often as the recorded
    ones'."""
    lead = ACT - 1
    m, d = env.model, mujoco.MjData(env.model)
    spec = env.controllers["robot0"].spec
    root = m.body_rootid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, spec.hand)]
    bodies = {o: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o) for o in env.objects}
    fingers = [1 + m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in spec.fingers]
    touching = {}  # demo -> per step, whether the arm touches any object
    acted = {}  # demo -> per step, the bodies acted on then or later in the step's gripper phase
    for e in stack:
        now = [acted_on(m, d, s, root) for s in np.asarray(e.states)]
        closed = e.actions[:, -1] > 0
        cuts = [0, *(np.flatnonzero(closed[1:] != closed[:-1]) + 1).tolist(), len(closed)]
        later = []
        for start, end in itertools.pairwise(cuts):
            # The first steps after a gripper event still show the hand letting go of (or closing on)
            # what the phase before worked with: they count to that phase.
            phase = set().union(*now[min(start + 10, end - 1) : end + 10])
            later += [phase | now[u] for u in range(start, end)]
        acted[e.name] = later
        touching[e.name] = [bool(b) for b in now]
    rates = {}
    for k in (0, lead):
        ds = AugmentedDemoDataset(
            stack,
            [CausalResample(num_per_episode=2, lead=k)],
            cameras=[],
            obs_horizon=OBS,
            action_horizon=ACT,
            cache_dir=tmp_path,
            progress=False,
        )
        episodes = list(ds.episodes)
        counts = {"recorded": [0, 0, 0], "CausalResample": [0, 0, 0]}
        resampled = 0
        for i in range(len(ds.index)):
            w = ds.index.window(i)
            ep = episodes[w.episode]
            steps = w.action_steps[~w.action_is_pad]
            closed = ep.actions[steps, -1] > 0
            made = ep.provenance.augmentation == "CausalResample"
            c = counts["CausalResample" if made else "recorded"]
            c[0] += 1
            c[1] += bool(np.any(~closed[:-1] & closed[1:]))
            c[2] += bool(w.action_is_pad.any())
            if not made or k == 0:
                continue
            # Frame stacks still stop at the cuts; the chunk where its reach says.
            ids = np.asarray(ep.extras[SEGMENT_KEY])
            assert np.array_equal(w.obs_is_pad, ~in_segment(np.arange(w.t - OBS + 1, w.t + 1), ids, w.t))
            assert np.array_equal(w.action_is_pad, np.arange(w.t, w.t + ACT) > ep.extras[REACH_KEY][w.t])
            src = stack[ep.provenance.source_demo]
            state, own = np.asarray(ep.states)[w.t], np.asarray(src.states)[w.t]
            pos, own_pos = object_positions(env, state)[0], object_positions(env, own)[0]
            for j, o in enumerate(env.objects):
                if np.linalg.norm(pos[j] - own_pos[j]) > 1e-9:
                    resampled += 1
                    for ahead in (range(w.t, w.t + lead + 1), steps):
                        assert not any(bodies[o] in acted[src.name][u] for u in ahead if u < len(src)), (
                            ep.name,
                            o,
                            w.t,
                        )
            if np.any(np.abs(state[fingers] - own[fingers]) > 1e-9):
                resampled += 1
                for ahead in (range(w.t, w.t + lead + 1), steps):
                    assert not any(touching[src.name][u] for u in ahead if u < len(src)), (ep.name, w.t)
        rates[k] = {origin: (grasps / n, padded / n) for origin, (n, grasps, padded) in counts.items()}
        if k:  # other tools read the reach from the file
            made = next(e for e in episodes if e.provenance.augmentation == "CausalResample")
            write_robomimic(ds.episodes, tmp_path / "lead.hdf5")
            back = read_robomimic(tmp_path / "lead.hdf5")[made.name].extras[REACH_KEY]
            assert np.array_equal(back, made.extras[REACH_KEY])
        assert k == 0 or resampled > 100 * len(stack)
    # The default: a Dataset draws with its chunk's lead; on its own, the transform with none.
    auto = CausalResample(num_per_episode=2)
    assert "lead" not in auto.config()
    AugmentedDemoDataset(
        stack, [auto], cameras=[], obs_horizon=OBS, action_horizon=ACT, cache_dir=tmp_path, progress=False
    )
    assert auto.config() == CausalResample(num_per_episode=2, lead=lead).config()
    with pytest.raises(ValueError, match="lead applies to mode='episode'"):
        CausalResample(mode="online", lead=lead)
    with pytest.raises(ValueError, match="lead must be None or a non-negative integer"):
        CausalResample(lead=-1)
    grasps, padded = rates[lead]["recorded"]
    assert grasps > 0 and rates[0]["recorded"] == (grasps, padded)
    assert rates[0]["CausalResample"][0] < 0.25 * grasps
    assert rates[lead]["CausalResample"][0] > 0.75 * grasps
    # Without a lead every cut pads the chunks before it; with one, chunks run on past the cuts.
    assert rates[0]["CausalResample"][1] > 2 * padded
    assert rates[lead]["CausalResample"][1] < 1.25 * padded


def test_a_finger_lead_lets_a_closed_hand_near_the_grasp_and_the_source_still_grasps(stack, env, tmp_path):
    """With lead = chunk - 1 but a finger lead of 1, a finger opening drawn from open to closed may stay
    until one step before the source's arm touches an object (contacts from plain MuJoCo), so the data
    show a narrowed hand told to open within the last `lead` steps before a grasp, which the lead alone
    never does. Replayed in MuJoCo from such a step, the source's own actions bring the hand to the touch
    with the source's finger opening and tool position: the actions a counterfactual item is taught
    from a closed hand hold."""
    lead, finger_lead = ACT - 1, 1
    m, d = env.model, mujoco.MjData(env.model)
    ctrl = env.controllers["robot0"]
    root = m.body_rootid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ctrl.spec.hand)]
    fingers = 1 + ctrl.finger_qpos_idx
    touching = {
        e.name: np.array([bool(acted_on(m, d, s, root)) for s in np.asarray(e.states)]) for e in stack
    }
    made = CausalResample(num_per_episode=2, gripper_openings="range", lead=lead, finger_lead=finger_lead)
    assert made.config()["finger_lead"] == finger_lead and made.config()["lead"] == lead
    ds = AugmentedDemoDataset(
        stack, [made], cameras=[], obs_horizon=OBS, action_horizon=ACT, cache_dir=tmp_path, progress=False
    )
    near, replayed = 0, 0
    for ep in ds.episodes:
        if ep.provenance.augmentation != "CausalResample":
            continue
        src = stack[ep.provenance.source_demo]
        states, own = np.asarray(ep.states), np.asarray(src.states)
        narrowed = np.abs(states[:, fingers] - own[:, fingers]).sum(1) > 1e-9
        touch = touching[src.name]
        for t in np.flatnonzero(narrowed):
            assert not touch[t : t + finger_lead + 1].any(), (ep.name, t)  # given back a step ahead
            upcoming = np.flatnonzero(touch[t + 1 : t + lead + 1])
            if not len(upcoming):
                continue
            near += 1
            if replayed >= 12:
                continue
            # The hand that reaches the touch from the counterfactual state under the source's actions,
            # beside the one that reaches it from the source's own state.
            end = t + 1 + int(upcoming[0])
            reached = []
            for start in (states[t], own[t]):
                env.set_state(start)
                for u in range(t, end):
                    env.step(src.actions[u])
                reached.append((ctrl.finger_positions().sum(), ctrl.eef_pose()[:3, 3].copy()))
            (cf_gap, cf_tool), (src_gap, src_tool) = reached
            assert abs(cf_gap - src_gap) < 1e-3, (ep.name, t, cf_gap, src_gap)
            assert np.linalg.norm(cf_tool - src_tool) < 5e-3, (ep.name, t)
            replayed += 1
    assert near > 10 and replayed == 12
    # Nothing changes where the finger lead is the lead's, or unset; a longer one is cut to the lead.
    assert "finger_lead" not in CausalResample(lead=lead, finger_lead=lead).config()
    assert "finger_lead" not in CausalResample(lead=lead).config()
    assert CausalResample(lead=3, finger_lead=9).effective_finger_lead == 3
    with pytest.raises(ValueError, match="finger_lead must be None or a non-negative integer"):
        CausalResample(finger_lead=-2)
    with pytest.raises(ValueError, match="finger_lead applies to mode='episode'"):
        CausalResample(mode="online", finger_lead=1)
