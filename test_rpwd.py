"""rpwd tests, in three tiers: unit tests of pure pieces, env contract tests, end-to-end CLI smoke runs.

Run: python -m pytest -q test_rpwd.py
"""
import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from gymnasium.utils.env_checker import check_env

import rpwd

ROOT = Path(__file__).resolve().parent
CFG = rpwd.EnvConfig()


def cli(*args, timeout=300, stdout=subprocess.PIPE):
    return subprocess.run([sys.executable, str(ROOT / "rpwd.py"), *args], stdout=stdout, stderr=subprocess.PIPE,
                          text=True, timeout=timeout, cwd=ROOT)


def step_state(**kw):
    """A neutral step of privileged quantities: on the centre line at cruise speed, nothing happening."""
    st = dict(lateral_offset=0.0, heading_error=0.0, speed=CFG.cruise_kmh / 3.6, v_par=CFG.cruise_kmh / 3.6,
              v_perp=0.0, ds=0.5, collision=False, lane_invasion=False, stalled_s=0.0, success=False,
              spawn_offset=0.0, lead_gap=30.0, overtaken=False, exceed_new=False, overtaken_new=False, off_band=False,
              ttc=math.inf, return_gain=0.0)
    st.update(kw)
    return st


# ----------------------------------------------------------------------------------------------------
# Tier 1: pure pieces
# ----------------------------------------------------------------------------------------------------


def test_action_layout():
    assert rpwd.action_to_controls(0) == (0.0, -0.2)
    assert rpwd.action_to_controls(7) == (0.3, 0.0)
    assert rpwd.action_to_controls(9) == (0.3, 0.2)
    for a in range(10):
        t, s = rpwd.action_to_controls(a)
        assert rpwd.controls_to_action(rpwd.THROTTLES.index(t), rpwd.STEERS.index(s)) == a


@pytest.mark.parametrize("term,bad,worse", [
    ("centre", dict(lateral_offset=0.5), dict(lateral_offset=-1.5)),
    ("heading", dict(heading_error=0.1), dict(heading_error=-0.4)),
    ("speed", dict(v_par=3.0), dict(v_par=3.0, v_perp=1.0)),
])
def test_lane_dense_penalties_grow_with_error(term, bad, worse):
    f = lambda **kw: rpwd.lane_dense_terms(step_state(**kw), CFG)[term]
    assert f() >= f(**bad) > f(**worse)


def test_lane_dense_signs():
    f = lambda **kw: rpwd.lane_dense_terms(step_state(**kw), CFG)
    assert f()["speed"] == pytest.approx(CFG.lane_speed)  # best at the target speed
    assert f(lane_invasion=True)["invasion"] == -CFG.lane_invasion
    assert f(collision=True)["collision"] == -CFG.lane_collision
    assert f(ds=1.0)["progress"] == pytest.approx(CFG.lane_progress) and f(ds=-1.0)["progress"] < 0
    assert f(success=True)["goal"] == 200.0 and f()["goal"] == 0
    slow = f(speed=0.1, v_par=0.1)
    assert slow["low_speed"] == -CFG.low_speed and slow["stall"] == 0
    assert f(speed=0.1, v_par=0.1, stalled_s=10.5)["stall"] == -CFG.stall_penalty
    assert f()["low_speed"] == 0 and f()["stall"] == 0


def test_overtake_dense_signs():
    f = lambda **kw: rpwd.overtake_dense_terms(step_state(**kw), CFG)
    assert f(v_par=5.0)["speed"] > f(v_par=3.0)["speed"] > f(v_par=3.0, v_perp=1.0)["speed"]
    assert f(ds=1.0)["progress"] == 60.0  # authors' code: 60 per metre toward the goal
    assert f(collision=True)["collision"] == -500.0  # paper value; the authors' code used 50
    assert f(off_band=True)["off_band"] == -500.0 and f()["off_band"] == 0  # leaving the road
    assert f(exceed_new=True)["exceed"] == 200.0 and f(overtaken_new=True)["overtake"] == 200.0
    assert f()["exceed"] == f()["overtake"] == 0
    # lane discipline: the spawn lane outside the passing window, the passing lane inside it
    assert f(lead_gap=30.0)["lane_discipline"] > 0  # far from the lead: keep the lane
    assert f(lead_gap=30.0, spawn_offset=4.0)["lane_discipline"] < 0  # early lane change
    assert f(lead_gap=3.0, spawn_offset=4.0)["lane_discipline"] > 0 > f(lead_gap=3.0)["lane_discipline"]  # pass!
    # and a pull into the lane to keep on every step
    assert f(lead_gap=30.0)["lane_centre"] == 0 > f(lead_gap=30.0, spawn_offset=1.0)["lane_centre"]
    assert f(lead_gap=3.0, spawn_offset=4.0)["lane_centre"] == 0 > f(lead_gap=3.0, spawn_offset=1.0)["lane_centre"]
    back = [f(lead_gap=-20.0, spawn_offset=dy) for dy in (4.0, 2.5, 1.0, 0.0)]  # past it: come back
    assert back[0]["lane_discipline"] < 0 < back[2]["lane_discipline"]
    assert [b["lane_centre"] for b in back] == sorted(b["lane_centre"] for b in back)  # pulls all the way in
    assert back[-1]["lane_centre"] == 0
    assert f(lead_gap=-5.0, spawn_offset=4.0, overtaken=True)["lane_centre"] < 0  # overtaken: window closed
    # the pull back past the window has its own coefficient; the goal (in the spawn lane) its own bonus
    ret = rpwd.EnvConfig(ot_return=6.0, ot_goal=200.0)
    h = lambda **kw: rpwd.overtake_dense_terms(step_state(**kw), ret)
    assert h(lead_gap=-20.0, spawn_offset=3.0)["lane_centre"] == -18.0 and h(lead_gap=30.0, spawn_offset=1.0)["lane_centre"] == -2.0
    assert h(lead_gap=3.0, spawn_offset=3.0)["lane_centre"] == -2.0  # in the window: ot_centre, to the passing lane
    assert h(success=True, overtaken=True)["goal"] == 200.0 and h()["goal"] == 0
    assert h(success=True)["goal"] == 0  # the goal line crossed in the passing lane: a success, no bonus
    assert f(success=True, overtaken=True)["goal"] == CFG.ot_goal
    # time-to-collision: off by default; on, it ramps from 0 at ot_ttc_seconds to -c at contact
    assert f(ttc=0.0)["ttc"] == 0
    t = lambda **kw: rpwd.overtake_dense_terms(step_state(**kw), rpwd.EnvConfig(ot_ttc=20.0, ot_ttc_seconds=3.0))
    assert t()["ttc"] == 0 == t(ttc=3.0)["ttc"] and t(ttc=1.5)["ttc"] == -10.0 and t(ttc=0.0)["ttc"] == -20.0
    # the former defaults: no discipline in the window, the pull only past it, leaving the road free
    old = rpwd.EnvConfig(ot_pass_lane=False, ot_off_band=0.0)
    g = lambda **kw: rpwd.overtake_dense_terms(step_state(**kw), old)
    assert g(lead_gap=3.0, spawn_offset=4.0)["lane_discipline"] == 0 == g(lead_gap=3.0)["lane_discipline"]
    assert g(lead_gap=30.0, spawn_offset=4.0)["lane_centre"] == 0 == g(lead_gap=-5.0, spawn_offset=4.0)["lane_centre"]
    assert g(lead_gap=-20.0, spawn_offset=2.5)["lane_centre"] < 0 and g(off_band=True)["off_band"] == 0


def test_overtake_spread_pays_the_way_back():
    """env.ot_overtake_spread: the same ot_overtake in sum, paid over the steps of the return instead of the one
    step within ot_overtake_centre of the spawn lane; staying out past the lead earns none of it."""
    drivers, paid = rpwd.overtake_drivers(), {}
    for spread in (False, True):
        env = rpwd.make_env("overtake", "train", "dense", seed=0, ot_overtake_spread=spread)
        for k in ("full", "pass_and_stay"):
            ep = rpwd.run_episode(env, drivers[k], route=0, seed=0)
            paid[spread, k] = [i["reward_terms"]["overtake"] for i in ep["infos"][1:]]
    assert sum(paid[False, "full"]) == pytest.approx(sum(paid[True, "full"])) == CFG.ot_overtake
    assert sum(x > 0 for x in paid[False, "full"]) == 1 and sum(x > 0 for x in paid[True, "full"]) >= 10
    assert max(paid[True, "full"]) < 0.1 * CFG.ot_overtake  # no step carries the bonus
    assert sum(paid[True, "pass_and_stay"]) == sum(paid[False, "pass_and_stay"]) == 0


def test_overtake_view_is_closer_than_the_lane_view():
    """env.ot_bev_metres (28 m) against bev_metres (40 m): the same car covers more pixels at the same size."""
    px = {}
    for task in rpwd.TASKS:
        obs, _ = rpwd.make_env(task, bev_size=32).reset(seed=0, options={"route": 0, "no_jitter": True})
        px[task] = int(np.all(obs["bev"].transpose(1, 2, 0) == [0, 0, 142], -1).sum())
    assert px["overtake"] > px["lane"] > 0


def test_leaving_the_overtake_band_pays_its_penalty():
    env = rpwd.make_env("overtake", "train", "dense", ot_off_band=500.0)
    ep = rpwd.run_episode(env, lambda o, i: rpwd.controls_to_action(1, 0), route=0, seed=0)  # hard right
    assert ep["termination"] == "off_band" and ep["infos"][-1]["reward_terms"]["off_band"] == -500.0
    assert all(i["reward_terms"]["off_band"] == 0 for i in ep["infos"][1:-1])


def test_overtake_dense_rewards_the_full_manoeuvre():
    """Scripted episodes on one train route: the full overtake earns clearly more dense reward than
    passing and staying in the passing lane, which earns more than following the lead."""
    env, drivers = rpwd.make_env("overtake", "train", "dense", seed=0), rpwd.overtake_drivers()
    full, stay, ram = (rpwd.run_episode(env, drivers[k], route=0, seed=0) for k in ("full", "pass_and_stay", "ram"))
    assert full["infos"][-1]["success"] and stay["infos"][-1]["exceed"] and not stay["infos"][-1]["overtaken"]
    assert full["return"] > stay["return"] + 300 > ram["return"] + 300


def test_sparse_reward_knobs():
    assert rpwd.sparse_reward(True, False, CFG) == 1.0
    assert rpwd.sparse_reward(False, True, CFG) == 0.0
    authors = rpwd.EnvConfig(success_reward=200.0, collision_penalty=150.0)
    assert rpwd.sparse_reward(True, False, authors) == 200.0 and rpwd.sparse_reward(False, True, authors) == -150.0


def test_goal_obs_is_ego_frame():
    # goal 10 m along +y, ego facing +y: straight ahead; ego facing +x: 10 m to the left
    assert np.allclose(rpwd.goal_obs([0, 10], [0, 0], np.pi / 2), [10, 0], atol=1e-5)
    assert np.allclose(rpwd.goal_obs([0, 10], [0, 0], 0.0), [0, 10], atol=1e-5)


def _line_seq(T=12, spacing=10.0, firsts=(0,)):
    """A synthetic sequence moving 'spacing' m per step along +x, facing +x."""
    achieved = np.stack([np.arange(T) * spacing, np.zeros(T)], -1).astype(np.float32)
    desired = np.tile([500.0, 0.0], (T, 1)).astype(np.float32)
    is_first = np.zeros(T, bool)
    is_first[list(firsts)] = True
    return {"achieved_goal": achieved, "desired_goal": desired, "reward": np.zeros(T, np.float32),
            "is_terminal": np.zeros(T, np.float32), "is_first": is_first, "mask": np.ones(T, np.float32),
            "heading": np.zeros(T, np.float32), "goal": rpwd.goal_obs(desired, achieved, np.zeros(T)),
            "bev": np.zeros((T, 3, 4, 4), np.uint8)}


def _check_copy(seq, c, radius=2.0):
    g = c["desired_goal"][0]
    assert np.all(c["desired_goal"] == g)  # one goal over the whole copy
    assert np.any(np.all(np.isclose(seq["achieved_goal"], g), -1))  # an achieved goal of the sequence
    (t_s,) = np.flatnonzero(c["reward"])
    assert c["reward"][t_s] == 1.0 and c["is_terminal"][t_s] == 1 and c["is_terminal"].sum() == 1
    hits = np.flatnonzero((np.linalg.norm(seq["achieved_goal"] - g, axis=-1) < radius) & ~seq["is_first"])
    assert t_s == hits[hits <= t_s][0]  # the first relabelled success
    assert np.all(c["mask"][t_s + 1:] == 0)
    assert np.allclose(c["goal"], rpwd.goal_obs(g, seq["achieved_goal"], seq["heading"]))
    assert c["bev"] is seq["bev"]  # observations other than the goal are shared, not copied
    return t_s


def test_her_relabel_invariants():
    seq = _line_seq()
    before = {k: v.copy() for k, v in seq.items()}
    out = rpwd.her_relabel(seq, k=4, horizon=5, rng=np.random.default_rng(0))
    assert len(out) == 5 and out[0] is seq
    assert all(np.array_equal(seq[k], before[k]) for k in seq)  # the original is untouched
    for c in out[1:]:
        _check_copy(seq, c)


def test_her_horizon_and_authors_variant():
    seq = _line_seq(T=40)
    gaps_capped, gaps_free = [], []
    for seed in range(40):
        for c in rpwd.her_relabel(seq, k=2, horizon=1, rng=np.random.default_rng(seed))[1:]:
            t_s = _check_copy(seq, c)
            gaps_capped.append(t_s)
        for c in rpwd.her_relabel(seq, k=2, horizon=None, rng=np.random.default_rng(seed))[1:]:
            _check_copy(seq, c)
    # with 10 m between steps the success step is the goal step itself; horizon 1 means t' = t0 + 1,
    # so the goal is never the first step; horizon None reaches far goals as well
    assert min(gaps_capped) >= 1
    far = [int(np.flatnonzero(c["reward"])[0]) for s in range(20)
           for c in rpwd.her_relabel(seq, k=4, horizon=None, rng=np.random.default_rng(s))[1:]]
    assert max(far) > 20


def test_her_respects_episode_boundaries():
    seq = _line_seq(T=16, firsts=(0, 8))
    for seed in range(30):
        for c in rpwd.her_relabel(seq, k=4, horizon=5, rng=np.random.default_rng(seed))[1:]:
            t_s = _check_copy(seq, c)
            episode = 0 if t_s < 8 else 1
            live = np.flatnonzero(c["mask"])
            assert np.all((live < 8) if episode == 0 else (live >= 8))  # never into the other episode
            assert t_s not in (0, 8)  # a first step carries no reward


def test_her_on_a_real_episode():
    env = rpwd.make_env("lane", "train", "sparse", seed=3)
    ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_action("lane", i), frames=False)
    infos = ep["infos"][:64]
    T = len(infos)
    seq = {"achieved_goal": np.stack([i["achieved_goal"] for i in infos]),
           "desired_goal": np.stack([i["desired_goal"] for i in infos]),
           "heading": np.array([i["heading"] for i in infos], np.float32),
           "reward": np.zeros(T, np.float32), "is_terminal": np.zeros(T, np.float32),
           "is_first": np.eye(T, dtype=bool)[0], "mask": np.ones(T, np.float32), "bev": np.zeros((T, 1))}
    seq["goal"] = rpwd.goal_obs(seq["desired_goal"], seq["achieved_goal"], seq["heading"])
    for c in rpwd.her_relabel(seq, rng=np.random.default_rng(0))[1:]:
        _check_copy(seq, c)


# ----------------------------------------------------------------------------------------------------
# Tier 2: env contract
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", rpwd.TASKS)
@pytest.mark.parametrize("split", rpwd.SPLITS)
@pytest.mark.parametrize("reward", rpwd.REWARDS)
def test_check_env(task, split, reward):
    env = rpwd.make_env(task, split, reward)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["bev"].shape == (3, 64, 64) and obs["bev"].dtype == np.uint8
    assert obs["flags"].dtype == np.float32 and obs["goal"].dtype == np.float32
    keys = {"lateral_offset", "heading_error", "speed", "collision", "lane_invasion", "distance", "progress",
            "success", "achieved_goal", "desired_goal"}
    keys |= {"lead_gap", "spawn_offset", "exceed", "overtaken"} if task == "overtake" else set()
    _, _, _, _, info2 = env.step(7)
    assert keys <= set(info) and keys <= set(info2)


def test_registered_ids_and_bev_size():
    env = gym.make("rpwd/Overtake-v0", split="test", reward="sparse")
    obs, _ = env.reset(seed=0)
    assert obs["bev"].shape == (3, 64, 64)
    assert gym.make("rpwd/Lane-v0").unwrapped.task == "lane"
    big = rpwd.make_env("lane", bev_size=128)
    assert big.reset(seed=0)[0]["bev"].shape == (3, 128, 128)


@pytest.mark.parametrize("size", [64, 32])  # 32: the cpu preset's view
@pytest.mark.parametrize("task", rpwd.TASKS)
def test_bev_is_semantic_and_egocentric(task, size):
    env = rpwd.make_env(task, "train", bev_size=size)
    obs, _ = env.reset(seed=0)
    assert obs["bev"].shape == (3, size, size)
    pix = obs["bev"].reshape(3, -1).T
    palette = {tuple(c) for c in rpwd.PALETTE}
    assert {tuple(p) for p in pix} <= palette  # no anti-aliasing: every pixel is one class
    present = {tuple(p) for p in pix}
    assert {(128, 64, 128), (157, 234, 50), (0, 0, 142), (0, 0, 0)} <= present
    # the ego sits in the centre column below the middle, (1 - behind) of the way down, and faces up (its box is
    # taller than wide): more road ahead than behind
    behind = env.cfg.bev_behind if task == "lane" else env.cfg.ot_bev_behind
    cls = (obs["bev"] == np.array([0, 0, 142])[:, None, None]).all(0)
    rows = np.flatnonzero(cls[:, size * 30 // 64:size * 34 // 64].any(1))
    cols = np.flatnonzero(cls[size // 2:].any(0))
    assert behind < 0.5 and abs((rows.min() + rows.max() + 1) / 2 - (1 - behind) * size) <= 1.5
    assert rows.max() - rows.min() > cols.max() - cols.min() and abs((cols.min() + cols.max() + 1) / 2 - size / 2) <= 1.5


def test_same_seed_same_frames_and_infos():
    def roll(seed):
        env = rpwd.make_env("overtake", "train", seed=seed)
        obs, _ = env.reset(seed=seed)
        frames, rng = [obs["bev"]], np.random.default_rng(1)
        for _ in range(60):
            obs, r, term, trunc, info = env.step(int(rng.choice([6, 7, 8])))
            frames.append(obs["bev"])
            if term or trunc:
                break
        return np.stack(frames), info["achieved_goal"], r
    a, b, c = roll(4), roll(4), roll(5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert not np.array_equal(a[1], c[1])


def _centreline(route, n=60):
    """Spawn-relative centreline samples (the route drawn in its own start frame)."""
    p0, h0, _ = route.pose(route.s_spawn)
    pts = np.array([route.pose(s)[0] for s in np.linspace(route.s_spawn, route.s_goal, n)]) - p0
    c, s = np.cos(h0), np.sin(h0)
    return pts @ np.array([[c, -s], [s, c]])


@pytest.mark.parametrize("task", rpwd.TASKS)
def test_train_and_test_routes_differ(task):
    train, test = rpwd.make_routes(task, "train"), rpwd.make_routes(task, "test")
    assert len(train) >= 6 and len(test) >= 4
    for te in test:
        for tr in train:
            geometry_differs = np.abs(_centreline(te) - _centreline(tr)).max() > 1.0
            lead_differs = task == "lane" or abs(te.lead["gap"] - tr.lead["gap"]) > 1 or abs(te.lead["speed"] - tr.lead["speed"]) > 0.05
            assert geometry_differs or lead_differs
    if task == "overtake":  # spawn/lead parameters come from disjoint ranges
        assert max(r.lead["gap"] for r in test) < min(r.lead["gap"] for r in train)
        assert min(r.lead["speed"] for r in test) > max(r.lead["speed"] for r in train)


def test_lane_train_routes_are_disjoint_pieces_of_one_road():
    routes = rpwd.make_routes("lane", "train")
    kinds = {r.kind for r in routes}
    assert kinds == {"reference"}
    ends = [_centreline(r)[-1] for r in routes]
    assert len({tuple(np.round(e, 1)) for e in ends}) == len(routes)  # ten different pieces
    test_kinds = {r.kind for r in rpwd.make_routes("lane", "test")}
    assert test_kinds == {"multi-turn", "single-turn", "straight"}


def test_reset_refuses_a_route_past_the_split():
    env = rpwd.make_env("lane", "test")
    n = len(env.routes)
    assert env.reset(seed=0, options={"route": n - 1})[1]["route"] == n - 1
    for bad in (n, -1, "1", 1.0):
        with pytest.raises(rpwd.RpwdError, match=f"route {bad} is not one of lane test's {n} routes"):
            env.reset(seed=0, options={"route": bad})


def test_longitudinal_model():
    env = rpwd.make_env("lane", "test")
    env.reset(seed=0, options={"route": 4})  # a straight road
    for _ in range(150):
        _, _, term, _, info = env.step(7)  # throttle 0.3, straight
    assert abs(info["speed"] * 3.6 - 20.0) < 1.5  # settles near 20 km/h
    for _ in range(30):
        _, _, term, _, info2 = env.step(2)  # throttle 0: coasts down
    assert info2["speed"] < info["speed"] * 0.5


def test_steering_sign_is_the_same_in_both_tasks():
    for task in rpwd.TASKS:
        env = rpwd.make_env(task, "train")
        env.reset(seed=0, options={"route": 0, "no_jitter": True})
        for _ in range(30):
            _, _, _, _, info = env.step(7)
        for _ in range(10):
            _, _, _, _, info = env.step(9)  # steer +0.2: turn left
        assert info["heading_error"] > 0.1 and info["lateral_offset"] > 0


def test_sparse_reward_zero_until_terminal_success():
    for task in rpwd.TASKS:
        env = rpwd.make_env(task, "train", "sparse")
        ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_action(task, i), seed=0)
        env.reset(seed=0)
        rewards = [i["reward_sparse"] for i in ep["infos"][1:]]
        assert ep["success"] and rewards[-1] == 1.0 and all(r == 0.0 for r in rewards[:-1])
        assert ep["return"] == 1.0
        assert ep["infos"][-1]["reward_terms"]  # the dense terms are still logged in info


def _success_rate(task, split, policy, seeds=3):
    env = rpwd.make_env(task, split, "sparse")
    wins = [rpwd.run_episode(env, policy, route=r, seed=s)["success"]
            for r in range(len(env.routes)) for s in range(seeds)]
    return float(np.mean(wins))


@pytest.mark.parametrize("split", rpwd.SPLITS)
def test_lane_is_solvable_from_info(split):
    assert _success_rate("lane", split, lambda o, i: rpwd.scripted_lane_action(i)) >= 0.8


def test_overtake_is_solvable_from_info():
    assert _success_rate("overtake", "train", lambda o, i: rpwd.scripted_overtake_action(i)) >= 0.8
    env = rpwd.make_env("overtake", "train")
    ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_overtake_action(i), seed=0)
    assert ep["infos"][-1]["exceed"] and ep["infos"][-1]["overtaken"]


@pytest.mark.parametrize("task", rpwd.TASKS)
def test_random_and_straight_driving_rarely_succeed(task):
    rng = np.random.default_rng(0)
    assert _success_rate(task, "train", lambda o, i: int(rng.integers(10)), seeds=2) <= 0.1
    assert _success_rate(task, "train", lambda o, i: 7, seeds=2) <= 0.1
    # on the test split straight driving only wins on straight roads
    env = rpwd.make_env(task, "test", "sparse")
    for r, route in enumerate(env.routes):
        if route.kind != "straight" and route.curvature_stats()["turns"]:
            assert not rpwd.run_episode(env, lambda o, i: 7, route=r, seed=0)["success"]


def test_overtake_collision_and_lane_departure():
    env = rpwd.make_env("overtake", "train")
    ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_lane_action(i), seed=0)  # never pulls out
    assert ep["termination"] == "collision" and ep["infos"][-1]["collision"]
    env = rpwd.make_env("lane", "train")
    ep = rpwd.run_episode(env, lambda o, i: 9, seed=0)  # hard left
    last = ep["infos"][-1]
    assert ep["termination"] == "collision" and abs(last["lateral_offset"]) > 2.0
    assert any(i["lane_invasion"] for i in ep["infos"])


def test_time_to_collision_warns_of_the_crash_ahead():
    """A car that keeps its lane behind the lead is charged for closing on it before it hits it; the scripted
    overtake, which pulls out in time, under half as much; nothing without the knob."""
    env = rpwd.make_env("overtake", "train", ot_ttc=20.0)
    ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_lane_action(i), seed=0)
    ttc = np.array([i["reward_terms"]["ttc"] for i in ep["infos"][1:]])
    assert ep["termination"] == "collision" and ttc[-1] < -15.0  # at contact: nearly the full -c
    warned = np.flatnonzero(ttc < 0)
    assert len(ep["infos"]) - 1 - warned[0] >= 10 and np.all(np.diff(ttc[warned[0]:]) <= 1e-9)  # >= 1 s ahead
    ep = rpwd.run_episode(env, lambda o, i: rpwd.scripted_action("overtake", i), seed=0)
    assert ep["infos"][-1]["success"] and sum(i["reward_terms"]["ttc"] for i in ep["infos"][1:]) > ttc.sum() / 2
    assert all(i["reward_terms"]["ttc"] == 0 for i in rpwd.run_episode(
        rpwd.make_env("overtake", "train"), lambda o, i: rpwd.scripted_lane_action(i), seed=0)["infos"][1:])


def test_bad_env_input_names_the_choices():
    with pytest.raises(rpwd.RpwdError, match="lane, overtake"):
        rpwd.make_env("highway")
    with pytest.raises(rpwd.RpwdError, match="train, test"):
        rpwd.make_env("lane", split="val")
    with pytest.raises(rpwd.RpwdError, match="dense, sparse"):
        rpwd.make_env("lane", reward="shaped")
    with pytest.raises(rpwd.RpwdError, match="bev_size"):
        rpwd.make_env("lane", bev_sise=32)
    with pytest.raises(rpwd.RpwdError, match="wants int"):
        rpwd.make_env("lane", bev_size="big")


def test_route_table_documents_every_route():
    rows = rpwd.route_table()
    assert {(r["task"], r["split"]) for r in rows} == {(t, s) for t in rpwd.TASKS for s in rpwd.SPLITS}
    assert all(50 <= r["length_m"] <= 75 for r in rows if r["task"] == "lane")
    assert all(r["length_m"] > 100 for r in rows if r["task"] == "overtake")


# ----------------------------------------------------------------------------------------------------
# Tier 3: CLI
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("args,needle", [
    (["--stage", "render", "--task", "highway"], "lane"),
    (["--stage", "render", "--split", "val"], "train"),
    (["--stage", "render", "--set", "env.bev_sise=32"], "bev_size"),
    (["--stage", "render", "--preset", "huge"], "smoke"),
    (["--stage", "dance"], "render"),
    (["--stage", "compare", "--run", "runs"], "--against"),
    (["--stage", "compare", "--run", "/nonexistent/run", "--against", "results/runs/lane/sparse/seed0"],
     "not a run directory"),
])
def test_cli_bad_input_is_one_line(args, needle):
    r = cli(*args)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr


@pytest.mark.parametrize("args,needle", [  # counts out of range, through main() in this process (no 4 s of imports)
    (["--stage", "render", "--seed", "-1"], "seed must be >= 0, got -1"),
    (["--stage", "teacher", "--preset", "smoke", "--set", "train.log_every=0"], "train.log_every must be >= 1"),
    (["--stage", "eval", "--run", "results/runs/lane/sparse/seed0", "--episodes", "0"], "episodes must be >= 1, got 0"),
    (["--stage", "matrix", "--preset", "smoke", "--jobs", "0"], "jobs must be >= 1"),
    (["--stage", "explore", "--episodes", "0"], "explore episodes must be >= 1, got 0"),
    (["--stage", "explore", "--set", "env.nope=1"], "unknown config key 'env.nope'"),  # was 'nope', unlike --set
    # a route past the split's used to wrap onto another one (99 % 12), under a file name without the route
    (["--stage", "render", "--route", "12"], "route 12 is not one of lane train's 12 routes (0-11)"),
    (["--stage", "render", "--task", "overtake", "--split", "test", "--route", "-1"],
     "route -1 is not one of overtake test's 4 routes (0-3)"),
])
def test_main_refuses_counts_out_of_range(args, needle, tmp_path, capsys):
    files = {p: p.stat().st_mtime for p in (rpwd.ROOT / "results").rglob("*") if p.is_file()}
    assert rpwd.main(args + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rpwd: error: ") and len(err.strip().splitlines()) == 1 and needle in err, err
    assert list(tmp_path.iterdir()) == []  # refused before any run directory, render or measurement was written
    assert {p: p.stat().st_mtime for p in (rpwd.ROOT / "results").rglob("*") if p.is_file()} == files


@pytest.mark.parametrize("exc, needle", [
    # torch's CPU allocator, as the paper preset's first update on a 24 GB CPU box said it (session 69)
    (RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you "
                  "tried to allocate 1610612736 bytes. Error code 12 (Cannot allocate memory)"), "asked for 1.50 GiB more"),
    (MemoryError("Unable to allocate 4.58 GiB for an array with shape (100000, 3, 128, 128) and data type uint8"),
     "Unable to allocate 4.58 GiB"),
    (rpwd.torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"), "CUDA out of memory"),
])
def test_out_of_memory_is_one_line(exc, needle, tmp_path, monkeypatch, capsys):
    """Sizes the machine cannot hold end in one line that says so, not a traceback; any other RuntimeError is a
    bug and keeps its traceback."""
    def boom(*args, **kwargs):
        raise exc
    monkeypatch.setattr(rpwd, "train", boom)
    assert rpwd.main(["--stage", "teacher", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rpwd: error: out of memory (") and len(err.strip().splitlines()) == 1 and needle in err, err
    # on a terminal the error starts a line of its own, not the end of the progress line it cut short
    bar = rpwd.Progress("dense lane seed0", 100, 0)
    bar.tty = True

    def cut_short(*args, **kwargs):
        bar.show(5, 1, 0, "ret 3", force=True)
        boom()
    monkeypatch.setattr(rpwd, "train", cut_short)
    assert rpwd.main(["--stage", "teacher", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("\rdense lane seed0 [") and "ret 3\033[K\nrpwd: error: out of memory (" in err, repr(err)
    assert not rpwd.Progress.drawn
    def bug(*args, **kwargs):
        raise RuntimeError("shape mismatch")
    monkeypatch.setattr(rpwd, "train", bug)
    with pytest.raises(RuntimeError, match="shape mismatch"):
        rpwd.main(["--stage", "teacher", "--out", str(tmp_path)])


def test_one_line_errors_gives_each_error_its_exit_code_and_one_line(capsys):
    """The one handler main() and a matrix cell's process share: bad input, a file system that said no and out of
    memory exit 2, a stop exits 130 and says how to resume, a bug keeps its traceback, a clean run keeps its code."""
    def raises(e):
        def fn():
            raise e
        return fn
    for e, code, line in [
        (rpwd.RpwdError("unknown task 'x'"), 2, "rpwd: error: unknown task 'x'"),
        (IsADirectoryError(21, "Is a directory", "run/config.yaml"), 2,
         "rpwd: error: [Errno 21] Is a directory: 'run/config.yaml'"),
        (MemoryError("Unable to allocate 4.58 GiB"), 2, "rpwd: error: out of memory (Unable to allocate 4.58 GiB)"),
        (KeyboardInterrupt(), 130, "rpwd: interrupted; the last checkpoint is kept, rerun the same command to resume"),
    ]:
        assert rpwd.exit_status(e)[0] == code
        assert rpwd.one_line_errors(raises(e)) == code
        err = capsys.readouterr().err
        assert err.startswith(line) and err.count("\n") == 1, (e, err)
    with pytest.raises(RuntimeError, match="shape mismatch"):
        rpwd.one_line_errors(raises(RuntimeError("shape mismatch")))
    assert rpwd.exit_status(RuntimeError("shape mismatch")) == (1, "")  # what Python exits with on a traceback
    assert rpwd.one_line_errors(lambda: 1) == 1 and rpwd.one_line_errors(lambda: Path(".")) == 0
    assert rpwd.one_line_errors(max, 3, 7) == 7  # arguments are passed on


def test_a_matrix_cell_that_the_file_system_refuses_ends_in_one_line(tmp_path):
    """A cell in its own process (--jobs 2) whose config.yaml cannot be written (a directory stands there): its
    log.txt ends in the CLI's one line, not a traceback, and the matrix log and error give the CLI's exit code."""
    (tmp_path / "m" / "lane" / "dense" / "seed0" / "config.yaml").mkdir(parents=True)
    r = cli("--stage", "matrix", "--preset", "smoke", "--tasks", "lane", "--seeds", "0", "--methods", "sparse",
            "--jobs", "2", "--out", str(tmp_path / "m"), "--results", str(tmp_path / "rep"))
    log = (tmp_path / "m" / "lane" / "dense" / "seed0" / "log.txt").read_text()
    assert r.returncode == 2 and "matrix cell lane/dense/0 failed (rpwd: error: [Errno 21] Is a directory" in r.stderr
    assert "Traceback" not in log and log.strip().splitlines()[-1].startswith("rpwd: error: [Errno 21] Is a directory")
    rows = [json.loads(l) for l in (tmp_path / "m" / "matrix_log.jsonl").read_text().splitlines()]
    assert [(row["method"], row["rc"]) for row in rows] == [("dense", 2)]


def test_a_replay_too_big_for_memory_is_one_line_in_the_cli_and_in_a_matrix_cell(tmp_path):
    """A real MemoryError (numpy cannot allocate a 10 PiB replay): one line from the CLI, and from a matrix cell
    in its own process (--jobs 2), whose log.txt holds that line instead of a traceback."""
    huge = ["--preset", "smoke", "--set", "train.replay_capacity=1000000000000"]
    r = cli("--stage", "teacher", "--out", str(tmp_path / "cli"), *huge)
    assert r.returncode == 2 and r.stderr.startswith("rpwd: error: out of memory (Unable to allocate"), r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1
    r = cli("--stage", "matrix", "--tasks", "lane", "--seeds", "0", "--methods", "sparse", "--jobs", "2",
            "--out", str(tmp_path / "m"), "--results", str(tmp_path / "rep"), *huge)
    log = (tmp_path / "m" / "lane" / "dense" / "seed0" / "log.txt").read_text()
    assert r.returncode == 2 and "matrix cell lane/dense/0 failed (rpwd: error: out of memory (" in r.stderr, r.stderr
    assert "Traceback" not in log and log.strip().splitlines()[-1].startswith("rpwd: error: out of memory ("), log


def test_unreadable_files_and_paths_are_one_line(smoke_teacher, tmp_path, capsys):
    """A report over an eval.json cut short, a metrics row edited into bad JSON, an --out that is a file: exit 2
    and one line naming the file, not a traceback."""
    rd = tmp_path / "runs" / "lane" / "dense" / "seed0"
    shutil.copytree(smoke_teacher / "lane" / "dense" / "seed0", rd, ignore=shutil.ignore_patterns("*.pt"))
    (rd / "eval.json").write_text('{"run": "cut sh')
    assert rpwd.main(["--stage", "report", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"rpwd: error: unreadable {rd / 'eval.json'} (JSONDecodeError") and err.count("\n") == 1
    lines = (rd / "metrics.jsonl").read_text().splitlines()
    (rd / "metrics.jsonl").write_text("\n".join(lines[:1] + ["{oops"] + lines[1:]) + "\n")
    with pytest.raises(rpwd.RpwdError, match=f"unreadable row 2 of {re.escape(str(rd))}"):
        rpwd.metrics_rows(rd)
    with pytest.raises(rpwd.RpwdError, match="unreadable row 2 of"):  # only a last row may be cut, and only on resume
        rpwd.read_jsonl(rd / "metrics.jsonl", cut_tail=True)
    (tmp_path / "afile").write_text("")
    assert rpwd.main(["--stage", "render", "--out", str(tmp_path / "afile")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rpwd: error: [Errno 20] Not a directory") and err.count("\n") == 1, err


def test_cli_render_and_bench(tmp_path, monkeypatch):
    r = cli("--stage", "render", "--task", "overtake", "--split", "test", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    import cv2
    img = cv2.imread(str(tmp_path / "render" / "overtake_test.png"))
    side = 2 * rpwd.load_config("cpu", "overtake").env.bev_size  # the preset's view, drawn at scale 2
    assert img is not None and img.shape[0] == side and img.shape[1] > 8 * side
    out = rpwd.bench_env(steps=50, repeats=1)
    assert set(out["speedup_vs_racetrack"]) == {"lane", "overtake"}
    assert all(v > 0 for v in out["steps_per_s"].values())
    # `--stage bench` itself, with each part at smoke sizes, from a kit root in tmp_path: with no --out it writes
    # results/bench/ there (where the issue and the README look), never runs/
    env, collect, agent_one, matmul = rpwd.bench_env, rpwd.bench_collect, rpwd.bench_agent_one, rpwd.bench_matmul
    monkeypatch.setattr(rpwd, "ROOT", tmp_path / "kit")
    monkeypatch.setattr(rpwd, "bench_env", lambda size: out)
    monkeypatch.setattr(rpwd, "bench_collect", lambda preset: collect("smoke", n_envs=(1, 2), rounds=3))
    monkeypatch.setattr(rpwd, "bench_agent", lambda preset: [agent_one("smoke", repeats=1)])
    monkeypatch.setattr(rpwd, "bench_matmul", lambda: matmul(256, 1))
    assert rpwd.main(["--stage", "bench"]) == 0
    result = json.loads((tmp_path / "kit" / "results" / "bench" / "bench.json").read_text())
    md = (tmp_path / "kit" / "results" / "bench" / "bench.md").read_text()
    assert not (tmp_path / "kit" / "runs").exists()
    assert result["command"] == "python rpwd.py --stage bench" and set(result["code"]) == {"commit", "modified"}
    assert md == rpwd.bench_markdown(result)
    ran = "bf16" if rpwd.use_bf16("auto") else "fp32"
    assert f"runs **{ran}** here" in md and rpwd.cpu_name(rpwd.machine_info()) in md
    a = result["agent"][0]
    assert f"| smoke | 4x8 | auto -> {ran} | {a['full_update_s']} | {a['update_gflop']} | {a['update_gflop_per_s']} |" in md
    assert a["update_gflop"] > 0 and result["matmul"]["gflop_per_s"] > 0
    assert f"one 256x256 matmul runs at {result['matmul']['gflop_per_s']} GFLOP/s" in md
    assert "| 2 | " in md and "| lane | " in md
    commit = result["code"]["commit"]  # the kit root here is no git checkout: no commit, and the line names none
    assert commit is None and "rpwd at" not in md
    assert "rpwd at abc1234 (modified)" in rpwd.bench_markdown({**result, "code": {"commit": "abc1234" + "0" * 33,
                                                                                  "modified": True}})


# ----------------------------------------------------------------------------------------------------
# Tier 1 (agent): pure pieces of the world model and actor-critic
# ----------------------------------------------------------------------------------------------------

import torch  # noqa: E402


def smoke_cfg(tmp_path=None, method="dense", task="lane", **sets):
    over = {"out": str(tmp_path) if tmp_path else "runs"}
    cfg = rpwd.load_config("smoke", task, method, over)
    for dotted, v in sets.items():
        node = cfg
        *parents, leaf = dotted.split("__")
        for p in parents:
            node = getattr(node, p)
        setattr(node, leaf, v)
    return cfg


@pytest.mark.parametrize("space", rpwd.TWOHOT_SPACES)
def test_symlog_and_two_hot_round_trip(space):
    x = torch.tensor([-12345.0, -3.0, 0.0, 0.5, 7.0, 1e4])
    assert torch.allclose(rpwd.symexp(rpwd.symlog(x)), x, rtol=1e-5)
    th = rpwd.TwoHot(255, space=space)
    enc = th.encode(x)
    assert torch.allclose(enc.sum(-1), torch.ones(6)) and (enc > 0).sum(-1).max() <= 2
    assert torch.allclose(th.decode(torch.log(enc + 1e-12)), x, rtol=1e-3, atol=1e-3)
    assert torch.isclose(th.loss(torch.log(enc + 1e-12), x), -(enc * torch.log(enc + 1e-12)).sum(-1)).all()


def test_two_hot_spaces_read_an_unsure_head_differently():
    """1% of the mass on a sparse +200: the symexp heads predict its expectation, 2.0; the symlog heads
    symexp(0.01 * symlog 200) = 0.054. A uniform (zero-initialised) head predicts 0 in both, exactly in symexp
    space, whose bins reach +-4.9e8."""
    for space, want in (("symlog", math.expm1(0.01 * math.log1p(200.0))), ("symexp", 2.0)):
        th = rpwd.TwoHot(255, space=space)
        p = 0.99 * th.encode(torch.tensor(0.0)) + 0.01 * th.encode(torch.tensor(200.0))
        assert th.decode(torch.log(p)).item() == pytest.approx(want, rel=1e-4), space
        assert th.decode(torch.zeros(4, 255)).abs().max() < 1e-6
    assert rpwd.TwoHot(255, space="symexp").decode(torch.zeros(4, 255)).abs().max() == 0.0
    with pytest.raises(rpwd.RpwdError, match="model.twohot"):
        rpwd.TwoHot(255, space="linear")


def test_lambda_return_by_hand():
    r = torch.tensor([[1.0], [2.0]])
    d = torch.tensor([[0.5], [0.5]])
    v = torch.tensor([[0.0], [10.0], [20.0]])
    ret = rpwd.lambda_return(r, d, v, lam=0.5)
    # R1 = 2 + 0.5 * 20 = 12;  R0 = 1 + 0.5 * (0.5 * 10 + 0.5 * 12) = 6.5
    assert torch.allclose(ret, torch.tensor([[6.5], [12.0]]))
    assert torch.allclose(rpwd.lambda_return(r, d, v, lam=0.0)[0], torch.tensor([1 + 0.5 * 10.0]))


def test_replay_returns_by_hand():
    """Replay lambda-returns at both ends of lambda, across an episode's end by a terminal and by the time limit."""
    r = torch.tensor([[0.0, 1, 2, 3, 4, 5]])
    boot = torch.tensor([[10.0, 20, 30, 40, 50, 60]])
    no = torch.zeros(1, 6, dtype=torch.bool)
    first = no.clone()
    first[0, 0] = True  # a replay sequence starts an episode's state at 0
    ret, w = rpwd.replay_returns(r, no, first, boot, 0.5, 0.0)  # one step: r_{t+1} + gamma boot_{t+1}
    assert torch.allclose(ret, torch.tensor([[11.0, 17, 23, 29, 35]])) and (w == 1).all()
    ret, _ = rpwd.replay_returns(r, no, first, boot, 0.5, 1.0)  # the whole sequence, boot only at its end
    assert torch.allclose(ret, torch.tensor([[5.4375, 8.875, 13.75, 21.5, 35]]))
    nxt = first.clone()
    nxt[0, 3] = True  # a new episode starts at step 3
    term = no.clone()
    term[0, 2] = True  # the old one ended at 2 in a collision: nothing after it, its last state has no target
    ret, w = rpwd.replay_returns(r, term, nxt, boot, 0.5, 1.0)
    assert torch.allclose(w, torch.tensor([[1.0, 1, 0, 1, 1]]))
    assert torch.allclose(ret[0, [0, 1, 3, 4]], torch.tensor([2.0, 2, 21.5, 35]))  # R1 = r2, R0 = 1 + 0.5 R1
    ret, w = rpwd.replay_returns(r, no, nxt, boot, 0.5, 1.0)  # ended at 2 by the time limit: its boot stands in
    assert torch.allclose(w, torch.tensor([[1.0, 1, 0, 1, 1]]))
    assert torch.allclose(ret[0, [0, 1]], torch.tensor([9.5, 17.0]))  # R1 = r2 + 0.5 boot2 = 17


def test_replay_value_loss_is_added_to_the_critic_alone():
    """train.repval adds its weighted replay loss to the critic's and nothing else: the same actor loss, the
    critic's loss larger by repval x the logged term, and that term is the critic's two-hot loss on the replay
    posteriors against replay_returns (plus the slow-critic regulariser)."""
    out = {}
    for rv in (0.0, 0.3):
        cfg = smoke_cfg(train__repval=rv)
        torch.manual_seed(0)
        agent = rpwd.Agent(cfg)
        seq, _ = _batch(cfg)
        b = agent.to_tensors(seq)
        with torch.no_grad():
            lat = agent.observe(b)
            torch.manual_seed(1)
            out[rv] = (agent.actor_critic_loss(lat, b), agent, lat, b)
    (a0, c0, l0), _, _, _ = out[0.0]
    (a1, c1, l1), agent, lat, b = out[0.3]
    assert "ac/repval" not in l0 and "repval" not in l0 and "repval" in l1
    assert torch.allclose(a0, a1) and l1["repval"] > 0
    assert torch.allclose(c1, c0 + 0.3 * l1["repval"], rtol=1e-5)
    tr, (B, T) = agent.cfg.train, b["reward"].shape
    with torch.no_grad():
        feat = rpwd.feat_of(lat["deter"], lat["stoch"])[:, :-1]
        torch.manual_seed(1)
        feats, _, _ = agent.imagine(lat["deter"].flatten(0, 1), lat["stoch"].flatten(0, 1))
        boot = agent.imagined_targets(feats, torch.ones(B * T))["ret"][0].view(B, T)
        ret, w = rpwd.replay_returns(b["reward"] * tr.reward_scale, b["is_terminal"], b["is_first"], boot, tr.gamma,
                                     tr.lam)
        logits, slow = agent.critic(feat), agent.slow_critic(feat).softmax(-1)
        want = (w * (agent.twohot.loss(logits, ret) - (slow * logits.log_softmax(-1)).sum(-1))).mean()
    assert torch.allclose(l1["repval"], want, rtol=1e-4), (l1["repval"], want)


def test_kl_with_free_bits_and_balancing():
    rssm = rpwd.RSSM(8, 4, 5, 8, 10, 8, 0.01)
    a = rssm.logits(torch.randn(3, 20))
    same_dyn, same_rep = rpwd.kl_losses(a, a, 1.0)
    assert torch.allclose(same_dyn, torch.ones(3)) and torch.allclose(same_rep, torch.ones(3))
    post = rssm.logits(torch.randn(3, 20) * 5).requires_grad_()
    prior = rssm.logits(torch.randn(3, 20) * 5).requires_grad_()
    kl = rpwd.categorical_kl(post, prior)
    dyn, rep = rpwd.kl_losses(post, prior, 0.0)
    assert torch.allclose(dyn, kl) and torch.allclose(rep, kl) and (kl > 0).all()
    dyn.sum().backward()
    assert post.grad is None or torch.all(post.grad == 0)  # dyn trains only the prior
    assert prior.grad.abs().sum() > 0
    assert torch.allclose(rpwd.kl_losses(post, prior, 1e6)[0], torch.full((3,), 1e6))


def test_open_loop_needs_the_runs_view_size():
    cfg = smoke_cfg()
    agent = rpwd.Agent(cfg)
    drive = lambda o, i: rpwd.scripted_action("lane", i)
    ep = rpwd.run_episode(rpwd.make_env("lane", **vars(cfg.env)), drive, route=0, seed=0, frames=True)
    ol = rpwd.open_loop(agent, ep, context=3, horizon=4)
    n = cfg.env.bev_size
    assert ol["real"].shape == ol["recon"].shape == (7, n, n, 3) and ol["recon"].dtype == np.uint8
    other = rpwd.run_episode(rpwd.make_env("lane", bev_size=n // 2), drive, route=0, seed=0, frames=True)
    with pytest.raises(rpwd.RpwdError, match=f"{n // 2} px but the agent sees {n} px"):
        rpwd.open_loop(agent, other, context=3, horizon=4)


def _batch(cfg, B=4, T=8, seed=0):
    env = rpwd.make_env(cfg.task, bev_size=cfg.env.bev_size)
    replay = rpwd.Replay(2000, env.observation_space["bev"].shape, seed)
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    first = True
    for i in range(300):
        a = int(rng.choice([6, 7, 8, 2]))
        obs, r, term, trunc, info = env.step(a)
        replay.add_step(obs, info, a, r, first=first, terminal=term)
        first = False
        if term or trunc:
            obs, info = env.reset()
            first = True
    return replay.sample(B, T)[0], replay


def test_count_gflop_counts_an_updates_work():
    """The bench's GFLOP per update: every matmul and convolution of an update works on rows of the batch, so
    doubling B doubles the count exactly; and it holds at least the encoder's convolutions, forward, by hand."""
    cfg = smoke_cfg()
    torch.manual_seed(0)
    agents = {B: (rpwd.Agent(cfg), _batch(cfg, B=B)[0]) for B in (4, 8)}
    g = {B: rpwd.count_gflop(lambda: agent.update(seq)) for B, (agent, seq) in agents.items()}
    assert g[8] == pytest.approx(2 * g[4], rel=1e-9)
    n, res, c_in, enc = 4 * cfg.train.seq_len, cfg.env.bev_size, 3, 0
    for c_out in rpwd._conv_stack(cfg.env.bev_size, cfg.model.cnn_depth):  # 4x4 kernels, stride 2
        res //= 2
        enc += 2 * n * res * res * c_out * c_in * 16
        c_in = c_out
    assert enc / 1e9 < g[4] < 100 * enc / 1e9


def test_world_model_loss_falls_on_a_fixed_batch():
    cfg = smoke_cfg()
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    agent.opt_wm = torch.optim.Adam(agent.wm.parameters(), lr=1e-3)
    seq, _ = _batch(cfg)
    b = agent.to_tensors(seq)
    losses = []
    for _ in range(40):
        loss, _, _, _ = agent.world_model_loss(b)
        agent.opt_wm.zero_grad()
        loss.backward()
        agent.opt_wm.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0]


def test_actor_learns_a_toy_imagined_reward():
    """Dynamics that copy the action into deter and a reward head paying 1 for action 9: the actor's
    probability of action 9 must rise from 10% to most of the mass."""
    cfg = smoke_cfg()
    cfg.train.ac_lr = 1e-3
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    agent.opt_actor = torch.optim.Adam(agent.actor.parameters(), lr=3e-3, eps=1e-5)
    rssm, D = agent.wm.rssm, cfg.model.deter
    uniform = torch.log(torch.full((cfg.model.stoch, cfg.model.classes), 1.0 / cfg.model.classes))

    def toy_step(deter, stoch, action):
        return torch.nn.functional.pad(action, (0, D - 10)), uniform.expand(len(action), -1, -1)
    rssm.img_step = toy_step
    th = agent.twohot

    class Reward(torch.nn.Module):
        def forward(self, feat):
            return torch.log(th.encode(feat[..., 9]) + 1e-9)

    class Cont(torch.nn.Module):
        def forward(self, feat):
            return torch.full((*feat.shape[:-1], 1), 10.0)
    agent.wm.reward, agent.wm.cont = Reward(), Cont()
    B, T = 8, 4
    lat = {"deter": torch.randn(B, T, D), "stoch": rssm.sample(rssm.logits(torch.randn(B, T, cfg.model.stoch * cfg.model.classes)))}
    b = {"mask": torch.ones(B, T), "is_terminal": torch.zeros(B, T)}
    feat = rpwd.feat_of(lat["deter"], lat["stoch"]).flatten(0, 1)
    p0 = agent.actor(feat).exp()[:, 9].mean().item()
    for _ in range(150):
        agent.ac_step(lat, b)
    p1 = agent.actor(feat).exp()[:, 9].mean().item()
    assert p0 < 0.2 and p1 > 0.6


def test_replay_respects_capacity_priorities_and_seed():
    cfg = smoke_cfg()
    seq, replay = _batch(cfg, B=5, T=8)
    assert seq["bev"].shape == (5, 8, 3, 64, 64) and seq["bev"].dtype == np.uint8
    assert seq["is_first"][:, 0].all()
    a, _ = _batch(cfg, B=5, T=8, seed=0)
    assert all(np.array_equal(a[k], seq[k]) for k in seq)  # seeded sampling
    pr = rpwd.Replay(50, (3, 4, 4), 0, prioritized=True, alpha=1.0, beta=0.7)
    for i in range(50):
        pr.add({"reward": 0.0, "is_first": i == 0})
    pr.update_priorities(np.arange(43), np.ones(43))
    pr.update_priorities(np.array([7]), np.array([100.0]))  # 100 / 142 of the mass with alpha = 1
    _, starts, w = pr.sample(256, 8)
    assert 0.6 < (starts == 7).mean() < 0.8
    assert w.max() == 1.0 and np.allclose(w[starts != 7], 1.0) and np.allclose(w[starts == 7], (1 / 100) ** 0.7)


def _goal_ring() -> "rpwd.Replay":
    """400 steps: one goal (+200) at 300, and terminal steps that pay nothing (exits) at 100 and 200."""
    r = rpwd.Replay(400, (3, 4, 4), 0)
    for i in range(400):
        r.add({"reward": 200.0 if i == 300 else 0.0, "is_first": i % 100 == 1, "is_terminal": i % 100 == 0 and i > 0})
    return r


def test_replay_draws_rewarding_sequences_at_reward_frac():
    """reward_frac of each batch holds a step with a nonzero reward, drawn after the uniform part and the
    terminal_frac part, so terminal_frac alone draws as before; a replay with no such step yet draws uniformly."""
    seq, starts, w = _goal_ring().sample(64, 8, terminal_frac=0.25, reward_frac=0.25)
    assert (seq["reward"][48:] == 200).any(1).all() and np.allclose(w, 1.0)
    assert seq["is_terminal"][32:48].any(1).all() and not (seq["reward"][32:48] == 200).any(1).all()  # exits too
    assert (seq["reward"][:32] == 200).any(1).mean() < 0.2  # uniform: the goal is in 2% of 8-step windows
    a, b = _goal_ring().sample(64, 8, terminal_frac=0.25), _goal_ring().sample(64, 8, terminal_frac=0.25, reward_frac=0.0)
    assert all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
    silent = rpwd.Replay(50, (3, 4, 4), 0)
    for i in range(50):
        silent.add({"reward": 0.0, "is_first": i == 0})
    assert silent.sample(8, 4, reward_frac=0.5)[0]["reward"].shape == (8, 4)
    with pytest.raises(rpwd.RpwdError, match="shares of one batch"):
        rpwd.load_config("smoke", overrides=["train.terminal_frac=0.6", "train.reward_frac=0.5"])


def test_head_weights_give_the_oversampled_draw_uniform_replays_expectation():
    """train.unbias_heads: with head_w, a batch drawn at terminal_frac / reward_frac estimates uniform replay's mean
    of any per-sequence quantity (here: holds the goal, holds an exit) without bias, where the unweighted draw
    overstates the goal ~10x; without oversampling every weight is 1. The flag needs uniform replay."""
    r = _goal_ring()
    starts = r._valid_starts(8)
    win = r._window(starts, 8)
    truth = {k: (r.data[k][win] != 0).any(1).mean() for k in ("reward", "is_terminal")}  # uniform replay's rates
    plain, weighted, ws = {k: [] for k in truth}, {k: [] for k in truth}, []
    for _ in range(300):
        seq, _, _ = r.sample(64, 8, terminal_frac=0.25, reward_frac=0.25, head_weights=True)
        w = seq["head_w"][:, 0]
        assert (seq["head_w"] == w[:, None]).all()  # one weight per sequence, on each of its steps
        ws.append(w.mean())
        for k in truth:
            held = (seq[k] != 0).any(1)
            plain[k].append(held.mean())
            weighted[k].append((w * held).mean())
    for k in truth:
        assert abs(np.mean(weighted[k]) - truth[k]) < 0.15 * truth[k], (k, np.mean(weighted[k]), truth[k])
    assert np.mean(plain["reward"]) > 5 * truth["reward"]  # what the heads saw unweighted
    assert abs(np.mean(ws) - 1) < 0.05  # E_q[u / q] = 1: the losses keep their scale
    assert np.allclose(r.sample(16, 8, head_weights=True)[0]["head_w"], 1.0)
    with pytest.raises(rpwd.RpwdError, match="needs train.prioritized false"):
        rpwd.load_config("smoke", overrides=["train.unbias_heads=true", "train.prioritized=true"])
    # in the world-model loss head_w scales the reward and continuation terms only
    cfg = smoke_cfg()
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    seq, _ = _batch(cfg)
    terms = {}
    for w in (None, 1.0, 0.5):
        if w is not None:
            seq["head_w"] = np.full_like(seq["reward"], w)
        with torch.no_grad():
            torch.manual_seed(1)  # the same posterior draws each time
            terms[w] = {k: float(v) for k, v in agent.world_model_loss(agent.to_tensors(seq))[1].items()}
    assert terms[None] == terms[1.0]
    for k, v in terms[0.5].items():
        assert v == pytest.approx(terms[None][k] * (0.5 if k in ("reward", "cont") else 1.0), rel=1e-5), k


def test_replay_draws_terminal_sequences_at_terminal_frac():
    """terminal_frac of each batch holds an episode's terminal step (here 2 terminals in 400 steps, which plain
    uniform replay puts in about 4% of its 8-step sequences); 0 draws exactly as before."""
    def ring(streams=2):
        r = rpwd.Replay(400, (3, 4, 4), 0, streams=streams)
        for k in range(streams):
            for i in range(200):
                r.add({"reward": float(i), "is_first": i % 100 == 0, "is_terminal": i == 150 + k}, stream=k)
        return r
    seq, starts, w = ring().sample(64, 8, terminal_frac=0.25)
    held = seq["is_terminal"].any(1)
    assert held[48:].all() and np.allclose(w, 1.0) and seq["bev"].shape == (64, 8, 3, 4, 4)
    assert held[:48].mean() < 0.2  # the rest is plain uniform replay
    # every drawn terminal sequence lies within one stream and runs in order (rewards count up by one)
    assert (np.diff(seq["reward"][48:], axis=1) == 1).all()
    a, b = ring().sample(64, 8), ring().sample(64, 8, terminal_frac=0.0)
    assert all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
    empty = rpwd.Replay(50, (3, 4, 4), 0)
    for i in range(50):
        empty.add({"reward": 0.0, "is_first": i == 0})
    assert empty.sample(8, 4, terminal_frac=0.5)[0]["reward"].shape == (8, 4)  # none yet: plain uniform replay


# ----------------------------------------------------------------------------------------------------
# Tier 1 (student): distillation and HER replay
# ----------------------------------------------------------------------------------------------------


def _teacher_and_student(method="sparse_d", same=True):
    tcfg, scfg = smoke_cfg(method="dense"), smoke_cfg(method=method)
    torch.manual_seed(0)
    teacher = rpwd.Agent(tcfg)
    torch.manual_seed(1)
    student = rpwd.Agent(scfg)
    if same:  # (sparse_d_code's phi head has no counterpart in the teacher)
        student.load_state_dict(teacher.state_dict(), strict=False)
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    student.attach_teacher(teacher)
    return teacher, student


def test_distillation_is_zero_for_identical_weights_and_positive_otherwise():
    seq, _ = _batch(smoke_cfg())
    for same in (True, False):
        teacher, student = _teacher_and_student(same=same)
        b = student.to_tensors(seq)
        torch.manual_seed(5)
        s_lat = student.observe(b, prior_deter=True)
        torch.manual_seed(5)
        t_lat = teacher.observe(b, prior_deter=True)
        dl = rpwd.distill_losses(s_lat, t_lat, b["mask"])
        if same:
            assert all(float(v) == 0.0 for v in dl.values()), dl
        else:
            assert all(float(v) > 0.0 for v in dl.values()), dl


def test_distillation_deter_terms_are_means_or_sums_over_elements_and_kls_sums_over_variables():
    g = torch.Generator().manual_seed(0)
    B, T, D, S, K = 2, 3, 5, 4, 3
    lat = lambda: {"deter": torch.randn(B, T, D, generator=g), "prior_deter": torch.randn(B, T, D, generator=g),
                   "post": torch.randn(B, T, S, K, generator=g).log_softmax(-1),
                   "prior": torch.randn(B, T, S, K, generator=g).log_softmax(-1)}
    s, t = lat(), lat()
    mask = torch.ones(B, T)
    mask[0, -1] = 0.0
    masked = lambda x: float((x * mask).sum() / mask.sum())
    mean, total = rpwd.distill_losses(s, t, mask), rpwd.distill_losses(s, t, mask, deter_norm="sum")
    for term, key in (("post_deter", "deter"), ("prior_deter", "prior_deter")):
        assert float(mean[term]) == pytest.approx(masked(((s[key] - t[key]) ** 2).mean(-1)), rel=1e-6)  # an MSE
        assert float(total[term]) == pytest.approx(D * float(mean[term]), rel=1e-6)  # the squared L2 norm
    for term, key in (("post_stoch", "post"), ("prior_stoch", "prior")):  # KL(teacher || student), summed over S
        kl = masked((t[key].exp() * (t[key] - s[key])).sum(-1).sum(-1))
        assert float(mean[term]) == float(total[term]) == pytest.approx(kl, rel=1e-6)


def test_every_distillation_knob_is_read_by_some_method_flag():
    """Resuming ignores the knobs a run's method does not read (METHOD_READS): a distill.* knob missing from the
    table would be ignored by every run."""
    read = set().union(*rpwd.METHOD_READS.values())
    assert {k for k in read if k.startswith("distill.")} == {f"distill.{f.name}" for f in dataclasses.fields(rpwd.DistillConfig)}
    assert all(hasattr(rpwd.MethodConfig(), part) for part in rpwd.METHOD_READS)
    flat = rpwd.flatten(dataclasses.asdict(rpwd.Config()))
    assert read <= set(flat)  # every key it names is a config key


def test_no_gradient_reaches_the_teacher_and_terms_scale_with_weights():
    seq, _ = _batch(smoke_cfg())
    teacher, student = _teacher_and_student(same=False)
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    student.update(seq)
    assert all(p.grad is None for p in teacher.parameters())
    assert all(torch.equal(before[k], v) for k, v in teacher.state_dict().items())
    b = student.to_tensors(seq)
    totals = {}
    for scale in (0.0, 1.0, 3.0):
        for name in ("post_deter", "post_stoch", "prior_deter", "prior_stoch"):
            setattr(student.cfg.distill, name, scale)
        torch.manual_seed(9)
        total, logs, *_ = student.student_loss(b)
        totals[scale] = float(total)
        terms = sum(v for k, v in logs.items() if k.startswith("distill/"))
    assert totals[3.0] - totals[0.0] == pytest.approx(3 * (totals[1.0] - totals[0.0]), rel=1e-3)
    assert totals[1.0] - totals[0.0] == pytest.approx(float(terms), rel=1e-3)


def test_her_replay_yields_k_plus_one_sequences_per_draw():
    cfg = smoke_cfg(method="sparse_her")
    seq, _ = _batch(cfg, B=3, T=8)
    out, used, free = rpwd.her_batch(seq, k=4, horizon=5, rng=np.random.default_rng(0), env_cfg=cfg.env)
    assert used == 1.0 and 0.0 <= free <= 1.0  # without min_goal_dist every copy is used
    assert out["reward"].shape == (15, 8)
    for i in range(3):
        assert np.array_equal(out["bev"][5 * i], seq["bev"][i]) and np.array_equal(out["reward"][5 * i], seq["reward"][i])
        for j in range(1, 5):
            row = {k: v[5 * i + j] for k, v in out.items()}
            t_s = int(np.flatnonzero(row["reward"])[0])
            assert row["is_terminal"][t_s] == 1 and np.all(row["mask"][t_s + 1:] == 0)
            assert np.all(row["desired_goal"] == row["desired_goal"][0])


def test_a_preset_can_hold_a_block_for_one_task(monkeypatch):
    """presets.<p>.tasks.<t> merges after the task block, for that preset and task only, and its methods.<m>
    after the method block, for that method only; a task or method name they do not know fails in one line."""
    blocks = rpwd.read_blocks()
    fake = {**blocks, "presets": {**blocks["presets"], "cpu": {**blocks["presets"]["cpu"],
                                                              "tasks": {"overtake": {"train": {"env_steps": 12345}}}}}}
    monkeypatch.setattr(rpwd, "read_blocks", lambda: fake)
    assert rpwd.load_config("cpu", "overtake").train.env_steps == 12345
    assert rpwd.load_config("cpu", "lane").train.env_steps != 12345 != rpwd.load_config("smoke", "overtake").train.env_steps
    assert rpwd.load_config("cpu", "overtake", overrides=["train.env_steps=7000"]).train.env_steps == 7000
    fake["presets"]["cpu"]["tasks"] = {"overtak": {}}
    with pytest.raises(rpwd.RpwdError, match="unknown presets.cpu.tasks 'overtak'"):
        rpwd.load_config("cpu", "lane")
    # ... and that block a block for one method, merged after the method's own block
    fake["presets"]["cpu"]["tasks"] = {"overtake": {"train": {"env_steps": 12345},
                                                    "methods": {"dense": {"train": {"terminal_frac": 0.5}}}}}
    teacher, student = rpwd.load_config("cpu", "overtake", "dense"), rpwd.load_config("cpu", "overtake", "sparse_d")
    assert teacher.train.terminal_frac == 0.5 and teacher.train.reward_scale == 100.0  # the method block (reward_scale) still applies
    assert student.train.terminal_frac == 0.0 and student.train.env_steps == teacher.train.env_steps == 12345
    assert rpwd.load_config("cpu", "lane", "dense").train.terminal_frac == 0.0
    assert rpwd.load_config("cpu", "overtake", "dense", overrides=["train.terminal_frac=0.1"]).train.terminal_frac == 0.1
    fake["presets"]["cpu"]["tasks"] = {"overtake": {"methods": {"dens": {}}}}
    with pytest.raises(rpwd.RpwdError, match="unknown presets.cpu.tasks.overtake.methods 'dens'"):
        rpwd.load_config("cpu", "overtake")


def test_a_gpu_sized_run_on_a_cpu_says_so():
    """The paper preset on a CPU gets a note naming its sizes and its updates (its first progress line after the
    prefill comes only once an update is done); on a GPU, and at the other presets, nothing."""
    paper = rpwd.load_config("paper", "lane", "dense")
    note = rpwd.cpu_note(paper)
    updates = (paper.train.env_steps - paper.train.prefill) * paper.train.train_ratio / (16 * 64)
    assert "sized for a GPU" in note and f"{updates:,.0f} updates of 16 x 64" in note and "--preset cpu" in note
    assert f"deter {paper.model.deter}" in note
    assert rpwd.cpu_note(rpwd.load_config("paper", "lane", "dense", overrides=["device=cuda"])) == ""
    assert all(rpwd.cpu_note(rpwd.load_config(p, t)) == "" for p in ("smoke", "cpu") for t in rpwd.TASKS)


def test_the_overtake_teachers_levers_stay_with_the_teacher():
    """configs.yaml: the cpu overtake teacher has the terminal-step levers, the time-to-collision term, the spread
    overtake bonus and three scripted envs; its students and the lane teacher have none of them."""
    teacher = rpwd.load_config("cpu", "overtake", "dense")
    assert (teacher.train.terminal_frac, teacher.train.reward_loss_scale, teacher.env.ot_ttc) == (0.25, 10.0, 20.0)
    assert teacher.train.scripted_envs == 3 and teacher.env.ot_overtake_spread
    for cfg in [rpwd.load_config("cpu", "overtake", m) for m in rpwd.STUDENT_METHODS] + [rpwd.load_config("cpu", "lane")]:
        assert (cfg.train.terminal_frac, cfg.train.reward_loss_scale, cfg.train.cont_scale, cfg.env.ot_ttc) == (0, 1, 1, 0)
        assert (cfg.train.scripted_envs, cfg.env.ot_overtake_spread) == (0, False)
    # the lane teacher's longer budget is its own too
    assert [rpwd.load_config("cpu", "lane", m).train.env_steps for m in ("dense", "sparse", "sparse_d")] == [30000, 20000, 20000]


def test_method_table_is_complete_and_matches_configs():
    blocks = rpwd.read_blocks()
    assert set(blocks["methods"]) == set(rpwd.METHODS)
    assert set(rpwd.STUDENT_METHODS) == {"sparse", "sparse_her", "sparse_d", "sparse_d_her", "sparse_d_code", "sparse_init",
                                         "sparse_pd"}
    for name, row in rpwd.METHODS.items():
        cfg = rpwd.load_config("smoke", "lane", name)
        assert cfg.method_cfg == row
        assert cfg.method_cfg.reward == ("dense" if name == "dense" else "sparse")


# ----------------------------------------------------------------------------------------------------
# Tier 1 (evaluation): metric arithmetic and the report
# ----------------------------------------------------------------------------------------------------


def _info(d=0.0, coll=False, inv=False, dist=1.0, success=False, **kw):
    return dict(lateral_offset=d, collision=coll, lane_invasion=inv, distance=dist, success=success, **kw)


def test_episode_metrics_and_aggregation():
    a = [_info()] + [_info(d=0.5, dist=100.0), _info(d=-1.5, inv=True, dist=100.0), _info(d=1.0, coll=True, dist=300.0)]
    b = [_info()] + [_info(d=0.0, dist=250.0), _info(d=0.0, dist=250.0, success=True)]
    ma, mb = rpwd.episode_metrics(a), rpwd.episode_metrics(b)
    assert ma["km"] == pytest.approx(0.5) and ma["collisions"] == 1 and ma["lane_invasions"] == 1
    assert ma["off_centre"] == pytest.approx(1.0)  # mean |d| over the three steps, not the reset
    agg = rpwd.aggregate([ma, mb])
    assert agg["success"] == 50.0
    assert agg["coll_per_km"] == pytest.approx(1 / 1.0)  # one collision over 1 km in total
    assert agg["lane_inv_per_km"] == pytest.approx(1.0)
    assert agg["off_centre"] == pytest.approx(0.5)  # mean of per-episode means


def test_overtaken_versus_exceed():
    passed = [_info(exceed=False, overtaken=False), _info(exceed=True, overtaken=False), _info(exceed=True, overtaken=False)]
    full = [_info(exceed=False, overtaken=False), _info(exceed=True, overtaken=True), _info(exceed=True, overtaken=True)]
    never = [_info(exceed=False, overtaken=False), _info(exceed=False, overtaken=False)]
    agg = rpwd.aggregate([rpwd.episode_metrics(e) for e in (passed, full, never, never)])
    assert agg["exceed"] == 50.0 and agg["overtaken"] == 25.0


def _fake_run(root, task, method, seed, success_seen, success_unseen, train_success=(0.0, 25.0)):
    rd = root / task / method / f"seed{seed}"
    rd.mkdir(parents=True)
    block = lambda s: {"aggregate": {"episodes": 4, "success": s, "coll_per_km": s / 10, "lane_inv_per_km": 1.0,
                                     "off_centre": 0.1, "km": 1.0, "greedy_success": s / 2}}
    (rd / "eval.json").write_text(json.dumps({"task": task, "method": method, "seed": seed,
                                              "splits": {"train": block(success_seen), "test": block(success_unseen)}}))
    (rd / "metrics.jsonl").write_text("\n".join(json.dumps({"step": s, "wall_s": 6.0 * s * (seed + 1),
                                                            "eval/success": success_seen * s / 200, "train/success": w})
                                                for s, w in zip((100, 200), train_success)))


def test_report_aggregates_across_seeds(tmp_path):
    runs = tmp_path / "runs"
    for seed, (a, b) in enumerate([(80.0, 40.0), (100.0, 60.0)]):
        _fake_run(runs, "lane", "sparse_d", seed, a, b)
    _fake_run(runs, "lane", "sparse", 0, 10.0, 0.0)
    (runs / "lane" / "sparse" / "seed0" / "checkpoint.pt").write_bytes(b"big")
    (runs / "lane" / "sparse" / "seed0" / "argv.json").write_text(json.dumps(
        {"machine": {"cpu_model": "Test Xeon", "cpu_bf16_flags": [], "torch_threads": 1}, "precision": {"bf16": False},
         "guest_gflop_s": 90.0, "resumed": [{"guest_gflop_s": 60.0, "guest_gflop_s_end": 120.0}]}))
    with open(runs / "lane" / "sparse" / "seed0" / "metrics.jsonl", "a") as f:  # two updates' actor logs
        f.write("\n" + "\n".join(json.dumps({"step": s, "ac/entropy": e, "ac/return_scale": r})
                                   for s, e, r in ((150, 2.2, 1.0), (200, 1.8, 3.5))))
    ev_path = runs / "lane" / "sparse" / "seed0" / "eval.json"  # the models' calibration on its seen episodes
    ev = json.loads(ev_path.read_text())
    ev["splits"]["train"]["aggregate"].update(value_t0=0.31, disc_return=122.4, terminal_steps=4, terminal_reward_pred=0.0123,
                                              terminal_reward_seen=200.0, terminal_cont=0.9981, crash_flag_pred=0.013)
    ev_path.write_text(json.dumps(ev))
    _fake_run(runs, "lane", "sparse_d", 2, 0.0, 0.0, train_success=(0.0, 0.0))  # never met its goal: void
    _fake_run(runs, "lane", "dense", 0, 0.0, 0.0, train_success=(0.0, 0.0))  # a dense run is never void
    (runs / "lane" / "dense" / "seed0" / "argv.json").write_text(json.dumps(  # a VM's CPU named by CPUID too
        {"machine": {"cpu_model": "AMD EPYC", "cpu_family": "26", "cpu_model_id": "2", "cpu_bf16_flags": ["avx512_bf16"],
                     "torch_threads": 2}, "precision": {"bf16": True}}))
    (runs / "lane" / "dense" / "seed0" / "config.yaml").write_text("train: {guest_reading: false}\n")  # smoke's
    summary = rpwd.report(runs, tmp_path / "results")
    assert summary["lane"]["dense"]["seen"]["n_seeds"] == 1
    node = summary["lane"]["sparse_d"]
    assert node["seen"]["success"] == {"mean": 90.0, "std": 10.0} and node["unseen"]["success"]["mean"] == 50.0
    assert node["seen"]["n_seeds"] == 2 and summary["lane"]["sparse"]["unseen"]["n_seeds"] == 1
    md = (tmp_path / "results" / "tables.md").read_text()
    assert "Table I" in md and "Table II" in md and "92.48" in md  # the paper's number beside the kit's
    # every seed on its own, with the greedy policy and the first training window that met the goal
    assert "| lane | Sparse + D (ours) | 80.0 / 40.0 (40.0 / 20.0), goal from 200 | 100.0 / 60.0 (50.0 / 30.0), goal from 200 |" in md
    assert "| lane | Dense | 0.0 / 0.0 (0.0 / 0.0), goal never met | – |" in md  # (the void seed 2 has no column)
    # the actor at the end: mean entropy of the last updates, the largest return scale, every training evaluation
    assert "entropy [nats] (uniform: 2.30)" in md
    assert "| lane | Sparse | 2.00, S ≤ 3.50; evaluations 5, 10 |" in md
    assert "| lane | Sparse + D (ours) | no update logged; evaluations 40, 80 | no update logged; evaluations 50, 100 |" in md
    # what the models know at the end: the terminal steps' reward and continuation heads, the critic against G
    assert "| lane | Sparse | r̂ 0.012 (r 200), ĉ 0.998, crash flag 0.01 (1); V(s0) 0.31 (G 122) |" in md
    assert "| lane | Dense | no terminal step; no critic logged | – |" in md
    assert (tmp_path / "results" / "curves_lane.png").exists() and (tmp_path / "results" / "bars_lane.png").exists()
    assert (tmp_path / "results" / "headline.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert saved["lane"]["sparse_d"]["unseen"]["success"]["std"] == 10.0
    assert (tmp_path / "results" / "runs" / "lane" / "sparse_d" / "seed1" / "eval.json").exists()
    assert not list((tmp_path / "results" / "runs").rglob("checkpoint.pt"))
    # the void run: out of the summary (2 seeds above, not 3), listed with its reason, its record kept apart
    assert "- lane / Sparse + D (ours) / seed2: never met its goal in training (train/success 0 in all 2" in md
    assert (tmp_path / "results" / "void" / "lane" / "sparse_d" / "seed2" / "eval.json").exists()
    assert not (tmp_path / "results" / "runs" / "lane" / "sparse_d" / "seed2").exists()
    # training wall clock: the last wall_s per run, void ones too (they cost the time); sparse_d ran 1200, 2400
    # and 3600 s -> 40 ± 16.3 min; with sparse and dense (1200 s each) all 5 runs 2.67 h
    assert "| lane | Sparse + D (ours) | 3 | 40.0 ± 16.3 | 2.00 |" in md and "All 5 runs: 2.67 h" in md
    # ... and the machines those timings came from, each with its bf16 units and precision
    # ... with the guest's speed each command recorded as it began and ended (a killed one: no end reading)
    assert "- Test Xeon, no bf16 units, fp32, 1 torch thread(s): 1 run(s); the guest's fp32 matmul" in md
    assert "read 60–120 GFLOP/s as they began and ended" in md
    assert "- unknown machine (no argv.json): 3 run(s); the guest's speed not recorded" in md
    assert ("- AMD EPYC (CPUID family 26 model 2), bf16 units (avx512_bf16), bf16, 2 torch thread(s): 1 run(s); "
            "the guest's speed not read (train.guest_reading off)") in md
    assert "| lane | Sparse + D (ours) | 2 | 90.00 ± 10.00 | 45.00 ± 5.00 | 50.00 ± 10.00 | 25.00 ± 5.00 |" in md
    assert "The matrix's log" not in md  # no matrix_log.jsonl: no line about it
    # the report's own records (runs/ and the void ones kept apart in void/) give the same report again, through
    # the CLI's --results as well
    r = cli("--stage", "report", "--runs", str(tmp_path / "results" / "runs"), "--results", str(tmp_path / "again"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "again" / "tables.md").read_text() == md
    assert (tmp_path / "again" / "summary.json").read_text() == (tmp_path / "results" / "summary.json").read_text()


def test_matrix_hours_are_the_union_of_the_cells_not_their_sum(tmp_path):
    runs = tmp_path / "runs"
    _fake_run(runs, "lane", "sparse", 0, 10.0, 0.0)
    # two cells at once (0-3600 and 1800-5400 s), a stop, then one more (9000-10800): 2.5 h summed over cells,
    # 2.0 h with one running (the 3600 s stop is not time the matrix ran)
    cells = [(0, 3600, 2), (1800, 5400, 2), (9000, 10800, 1)]
    (runs / "matrix_log.jsonl").write_text("\n".join(json.dumps({"task": "lane", "method": "sparse", "seed": i, "start": a,
                                                                 "end": b, "rc": 0, "jobs": j})
                                                     for i, (a, b, j) in enumerate(cells)) + "\n")
    hours = rpwd.matrix_hours(runs)
    assert hours == {"cells": 3, "sum_h": 2.5, "busy_h": 2.0, "jobs": [1, 2]}
    assert rpwd.matrix_hours(tmp_path / "elsewhere") is None
    rpwd.report(runs, tmp_path / "results")
    line = ("The matrix's log (`matrix_log.jsonl`, training and evaluation): 3 cell run(s), 2.50 h summed over cells, "
            "2.00 h with at least one cell running (--jobs 1, 2).")
    assert line in (tmp_path / "results" / "tables.md").read_text()
    # the log travels with the records, so a report of the committed records says the same
    rpwd.report(tmp_path / "results" / "runs", tmp_path / "results")
    assert line in (tmp_path / "results" / "tables.md").read_text()


# ----------------------------------------------------------------------------------------------------
# Tier 3: end-to-end smoke runs of the training stages
# ----------------------------------------------------------------------------------------------------


def test_same_seed_same_first_losses(tmp_path):
    rows = []
    for name in ("a", "b"):
        cfg = smoke_cfg(tmp_path / name, train__env_steps=200, train__log_every=200, train__eval_every=10_000)
        rd = rpwd.train(cfg)
        rows.append(rpwd.metrics_rows(rd))
    strip = lambda r: {k: v for k, v in r.items() if k != "wall_s"}
    assert [strip(r) for r in rows[0]] == [strip(r) for r in rows[1]]
    assert any("wm/image" in r for r in rows[0])


@pytest.fixture(scope="module")
def smoke_teacher(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_teacher_smoke_leaves_a_self_describing_run(smoke_teacher):
    rd = smoke_teacher / "lane" / "dense" / "seed0"
    for f in ("config.yaml", "argv.json", "metrics.jsonl", "checkpoint.pt"):
        assert (rd / f).exists(), f
    rows = rpwd.metrics_rows(rd)
    assert rows and all("step" in r for r in rows) and any("eval/success" in r for r in rows)
    ck = torch.load(rd / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ck["state"]["finished"] and ck["state"]["step"] == 300
    meta = json.loads((rd / "argv.json").read_text())
    code = meta["code"]  # the commit behind the numbers
    # the smoke preset skips the guest's speed reading (train.guest_reading; test_resume_after_kill reads it)
    assert "guest_gflop_s" not in meta and "guest_gflop_s_end" not in meta
    assert isinstance(code["modified"], bool)
    if (Path(rpwd.__file__).parent / ".git").exists():
        assert re.fullmatch("[0-9a-f]{40}", code["commit"])
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(smoke_teacher))
    assert r.returncode == 0 and "already finished" in r.stdout  # a finished run is not retrained


@pytest.mark.parametrize("method", rpwd.STUDENT_METHODS)
def test_every_student_method_runs(smoke_teacher, method):
    r = cli("--stage", "student", "--method", method, "--preset", "smoke", "--out", str(smoke_teacher))
    assert r.returncode == 0, r.stderr[-2000:]
    rd = smoke_teacher / "lane" / method / "seed0"
    rows = rpwd.metrics_rows(rd)
    logged = set().union(*rows)
    if rpwd.METHODS[method].distill:
        assert {"distill/post_deter", "distill/post_stoch", "distill/prior_deter", "distill/prior_stoch"} <= logged
    if rpwd.METHODS[method].policy_distill:
        assert "distill/policy" in logged
    meta = json.loads((rd / "argv.json").read_text())  # the run names the teacher file it read, its env step
    assert meta.get("teacher") == ({"path": str(smoke_teacher / "lane" / "dense" / "seed0" / "checkpoint.pt"),
                                    "env_step": 300, "run_finished": True}  # and whether the teacher's run was done
                                   if rpwd.METHODS[method].uses_teacher else None)
    assert "has not finished" not in r.stderr
    assert not any(k.startswith("distill/") for k in logged) or method in ("sparse_d", "sparse_d_her", "sparse_d_code",
                                                                            "sparse_pd")


@pytest.fixture(scope="module")
def smoke_overtake_teacher(tmp_path_factory):
    out = tmp_path_factory.mktemp("overtake_runs")
    r = cli("--stage", "teacher", "--task", "overtake", "--preset", "smoke", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_overtake_teacher_and_student_smoke(smoke_overtake_teacher):
    r = cli("--stage", "student", "--method", "sparse_d_her", "--task", "overtake", "--preset", "smoke",
            "--out", str(smoke_overtake_teacher))
    assert r.returncode == 0, r.stderr[-2000:]


def _kill_after_first_checkpoint(args: list, ck: Path, wait: float) -> dict:
    """Start a training CLI, SIGKILL it `wait` s after its first checkpoint appears; the checkpoint's state."""
    import time
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    t0 = time.time()
    while not ck.exists() and time.time() - t0 < 120:
        time.sleep(0.1)
    time.sleep(wait)
    proc.kill()  # SIGKILL: no handler runs
    proc.wait()
    return torch.load(ck, map_location="cpu", weights_only=True)["state"]


def test_resume_after_kill(tmp_path):
    args = [sys.executable, str(ROOT / "rpwd.py"), "--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "train.guest_reading=true", "train.env_steps=2000", "train.ckpt_every=5"]
    ck = tmp_path / "lane" / "dense" / "seed0" / "checkpoint.pt"
    step = _kill_after_first_checkpoint(args, ck, 1.0)["step"]
    assert 0 < step < 2000
    with open(ck.parent / "metrics.jsonl", "a") as f:  # and a last row cut short (a write that ran out of disk)
        f.write('{"step": 99999, "wm/ima')
    r = subprocess.run(args[:-2] + ["train.env_steps=400", "train.ckpt_every=5"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "resuming" in r.stdout
    assert torch.load(ck, map_location="cpu", weights_only=True)["state"]["finished"]
    rd = ck.parent  # the run describes itself: the first command, each resuming one, the config it now runs
    meta = json.loads((rd / "argv.json").read_text())
    assert "train.env_steps=2000" in meta["argv"] and [m["at_env_step"] for m in meta["resumed"]] == [step]
    assert "train.env_steps=400" in meta["resumed"][0]["argv"]
    # the guest's speed (train.guest_reading) as each command began; as it ended only for the one that finished
    assert meta["guest_gflop_s"] > 0 and "guest_gflop_s_end" not in meta and meta["resumed"][0]["guest_gflop_s_end"] > 0
    assert yaml.safe_load((rd / "config.yaml").read_text())["train"]["env_steps"] == 400
    steps = [r["step"] for r in rpwd.metrics_rows(rd)]  # the cut row dropped, the rows after the checkpoint redone
    assert 99999 not in steps and steps == sorted(steps) and steps[-1] == 400


def _updating_past(rd: Path, step: int = 0) -> bool:
    """Whether a training run logs a metrics row past the prefill and past env step `step` (a resume's)."""
    try:
        return any(r["updates"] > 0 and r["step"] > step for r in rpwd.metrics_rows(rd, "updates"))
    except (OSError, ValueError):  # not written yet, or a row read while it is being appended (RpwdError too)
        return False


def test_sigterm_and_ctrl_c_stop_training_after_a_checkpoint(tmp_path):
    """A scheduler's SIGTERM or a Ctrl-C (SIGINT) during training: the round under way finishes, a checkpoint is
    written, exit 130 with one line on stderr; the same command resumes from that step. No update-count or
    clock checkpoint could have come first here, so the checkpoint is the stop's."""
    import signal
    import time
    args = [sys.executable, str(ROOT / "rpwd.py"), "--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "train.env_steps=100000", "train.ckpt_every=1000000", "train.ckpt_minutes=1000"]
    rd = tmp_path / "lane" / "dense" / "seed0"
    steps = [0]
    for sig in (signal.SIGTERM, signal.SIGINT):
        # the child's SIGINT as a terminal's is: a suite started in the background (`cmd &` in a script) ignores
        # SIGINT, its children inherit that, and the kit leaves an ignored signal ignored (as nohup asks)
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.time() + 180
            while time.time() < deadline and not _updating_past(rd, steps[-1]):
                time.sleep(0.2)
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=120)
        finally:  # a run that did not stop is not left training beside the rest of the suite
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        state = torch.load(rd / "checkpoint.pt", map_location="cpu", weights_only=True)["state"]
        assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
        assert err.strip().splitlines()[-1].startswith("rpwd: interrupted; the last checkpoint is kept")
        assert f"stopped by {sig.name} at env step {state['step']}, update {state['updates']}" in out
        assert state["step"] > steps[-1] and state["updates"] > 0 and not state["finished"]
        if steps[-1]:
            assert f"resuming from {rd / 'checkpoint.pt'} at env step {steps[-1]}," in out
        steps.append(state["step"])
    r = subprocess.run(args + [f"train.env_steps={steps[-1] + 40}"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and f"at env step {steps[-1]}," in r.stdout, r.stderr[-2000:]


def test_compare_finds_a_reproduced_run_and_the_first_value_that_differs(smoke_teacher, tmp_path):
    """--stage compare: a record of a run (its files less the checkpoint, as results/runs/ keeps them) is the same
    run, the wall clock aside. One loss off in its last bit, one evaluation episode, a changed knob or a missing row
    makes it differ, named, with exit code 1."""
    rd, rec = tmp_path / "run", tmp_path / "record"
    episodes = [{"route": "lane-train-0", "success": 1.0}, {"route": "lane-train-1", "success": 0.0}]
    for d in (rd, rec):
        d.mkdir()
        for f in ("config.yaml", "argv.json", "metrics.jsonl"):
            shutil.copy(smoke_teacher / "lane" / "dense" / "seed0" / f, d / f)
        (d / "eval.json").write_text(json.dumps({"run": str(d), "splits": {"train": {"episodes": episodes}}}))
    rows = rpwd.metrics_rows(rec)
    write_rows = lambda rs: (rec / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rs))
    rows[-1]["wall_s"] += 5.0  # another machine's clock
    write_rows(rows)
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec))
    assert r.returncode == 0 and r.stdout.startswith("same:"), r.stdout + r.stderr
    read_end, write_end = os.pipe()  # `| head` that has left: the reader is gone before the first write
    os.close(read_end)
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec), stdout=write_end)
    os.close(write_end)
    assert r.returncode == 141 and r.stderr == "", r.stderr  # no traceback, and the status a shell gives
    episodes[1]["success"] = 1.0  # the record's second episode met its goal: named by split, episode and key
    (rec / "eval.json").write_text(json.dumps({"run": str(rec), "splits": {"train": {"episodes": episodes}}}))
    res = rpwd.compare_runs(rd, rec)
    assert not res["same"] and res["differ"] == 1 and res["first"] == "eval.json, splits.train.episodes.1.success: 0.0 against 1.0"
    assert res["keys"] == ["splits.train.episodes.*.success"] and res["max_rel"] == 1.0
    (rec / "eval.json").unlink()  # only one side evaluated: the rows alone are compared
    row = next(r for r in reversed(rows) if "wm/image" in r)
    row["wm/image"] = math.nextafter(row["wm/image"], math.inf)
    write_rows(rows)
    res = rpwd.compare_runs(rd, rec)
    assert not res["same"] and res["differ"] == 1 and f"env step {row['step']}, wm/image" in res["first"]
    assert res["keys"] == ["wm/image"] and 0 < res["max_rel"] < 1e-15 and res["max_rel_at"] == f"env step {row['step']}, wm/image"
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec))
    assert r.returncode == 1 and r.stdout.startswith("differ:") and "wm/image" in r.stdout, r.stdout + r.stderr
    assert "largest relative difference" in r.stdout and "in 1 key(s): wm/image" in r.stdout
    # rounding in the last bit is within a tolerance the user names, and the largest difference is still shown
    assert rpwd.compare_runs(rd, rec, rtol=1e-12)["same"] and not rpwd.compare_runs(rd, rec, rtol=1e-17)["same"]
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec), "--rtol", "1e-12")
    assert r.returncode == 0 and r.stdout.startswith("same to 1e-12 relative:") and "wm/image" in r.stdout, r.stdout
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec), "--rtol", "-1")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--rtol" in r.stderr, r.stderr
    row["wm/image"] = math.nextafter(row["wm/image"], -math.inf)  # back to equal
    write_rows(rows[:-1])
    res = rpwd.compare_runs(rd, rec)
    assert not res["same"] and res["differ"] == 0 and res["rows"] == [len(rows), len(rows) - 1]
    write_rows(rows)
    cfg = yaml.safe_load((rec / "config.yaml").read_text())
    cfg["train"]["wm_lr"] *= 2
    cfg["distill"]["post_deter"] = 0.5  # a knob the teacher never reads is no difference,
    cfg["train"]["guest_reading"] = not cfg["train"]["guest_reading"]  # nor one that changes no logged value
    cfg["train"]["ckpt_minutes"] *= 2
    (rec / "config.yaml").write_text(yaml.safe_dump(cfg))
    res = rpwd.compare_runs(rd, rec)
    assert not res["same"] and res["differ"] == 0 and res["config_diff"] == ["train.wm_lr"]
    (rec / "metrics.jsonl").write_text('{"step": 1000, "wm/ima')  # a record cut short: one line, exit 2
    r = cli("--stage", "compare", "--run", str(rd), "--against", str(rec))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "unreadable row 1 of" in r.stderr


def test_resume_checks_only_the_knobs_that_touch_the_run(smoke_teacher):
    """A finished lane teacher is not refused over overtake reward knobs, nor over the sparse reward and the
    distillation weights it never reads (METHOD_READS), and is refused over its own."""
    out = str(smoke_teacher)
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", out, "--set", "env.ot_centre=3.0",
            "env.success_reward=1.0", "distill.post_deter=0.5")
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", out, "--set", "env.lane_centre=3.0")
    assert r.returncode == 2 and "env.lane_centre" in r.stderr


def test_resume_ignores_a_knob_added_later_at_its_default(smoke_teacher, tmp_path):
    """A run made before a knob existed behaved as its default: resuming it is not refused over that knob."""
    src = smoke_teacher / "lane" / "dense" / "seed0"
    rd = tmp_path / "lane" / "dense" / "seed0"
    shutil.copytree(src, rd)
    ck = rpwd.load_checkpoint(rd / "checkpoint.pt")
    old = yaml.safe_load(ck["config"])
    del old["her"]["min_goal_dist"]
    ck["config"] = yaml.safe_dump(old, sort_keys=False)
    rpwd.save_checkpoint(rd / "checkpoint.pt", ck)
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path))
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path), "--set", "her.min_goal_dist=2.0")
    assert r.returncode == 2 and "her.min_goal_dist" in r.stderr
    # a knob that acts only while training is said to change nothing on a finished run, not dropped in silence
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path), "--set", "train.eval_per_route=2")
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]
    assert "a finished run does not read train.eval_per_route again (--stage eval --run DIR --episodes N" in r.stdout


def test_resume_refuses_a_distilled_run_of_the_former_deter_sum(smoke_teacher, tmp_path):
    """A sparse_d run made before distill.deter_norm existed trained on the sum form: resuming it under the default
    mean is refused with a line naming the knob, and goes on with the knob set to sum. A run that reads no
    distillation knob (the teacher) is not refused over it. Once finished, the student needs no teacher."""
    teacher = smoke_teacher / "lane" / "dense" / "seed0"
    r = cli("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path),
            "--teacher", str(teacher / "checkpoint.pt"), "--set", "train.env_steps=200")
    assert r.returncode == 0, r.stderr[-2000:]
    shutil.copytree(teacher, tmp_path / "lane" / "dense" / "seed0")
    for method in ("sparse_d", "dense"):
        ck_path = tmp_path / "lane" / method / "seed0" / "checkpoint.pt"
        ck = rpwd.load_checkpoint(ck_path)
        old = yaml.safe_load(ck["config"])
        del old["distill"]["deter_norm"]
        ck["config"] = yaml.safe_dump(old, sort_keys=False)
        rpwd.save_checkpoint(ck_path, ck)
    student = ("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path),
               "--set", "train.env_steps=200")
    r = cli(*student)
    assert r.returncode == 2 and "distill.deter_norm" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    r = cli(*student, "distill.deter_norm=sum")  # one more --set pair
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path))
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]
    # a finished student is told so before its teacher is read: it needs it no more
    shutil.rmtree(tmp_path / "lane" / "dense")
    r = cli(*student, "distill.deter_norm=sum")
    assert r.returncode == 0 and "already finished" in r.stdout, r.stderr[-2000:]


def test_her_goal_stream_is_checkpointed(tmp_path):
    cfg = smoke_cfg(tmp_path, method="sparse_her", train__env_steps=200)
    ck = rpwd.load_checkpoint(rpwd.train(cfg) / "checkpoint.pt")
    fresh = np.random.default_rng(cfg.seed + 7).bit_generator.state
    assert ck["rng"]["her"]["bit_generator"] == fresh["bit_generator"] and ck["rng"]["her"] != fresh  # it advanced


def test_write_text_atomic_keeps_the_previous_file_when_killed(tmp_path, monkeypatch):
    """What eval.json, summary.json and a resume's rewritten metrics.jsonl and argv.json are written with: a
    write killed before its rename (here the rename itself) leaves the previous file whole."""
    path = tmp_path / "eval.json"
    path.write_text('{"old": 1}')

    def killed(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(rpwd.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        rpwd.write_text_atomic(path, '{"new": 2}')
    assert json.loads(path.read_text()) == {"old": 1}
    monkeypatch.undo()
    rpwd.write_text_atomic(path, '{"new": 2}')
    assert json.loads(path.read_text()) == {"new": 2} and not (tmp_path / "eval.json.tmp").exists()

    def disk_full(tmp):  # a write that fails part-way (ENOSPC) leaves no partial temp file holding the space
        tmp.write_bytes(b"x" * 1000)
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        rpwd.write_atomic(path, disk_full)
    assert json.loads(path.read_text()) == {"new": 2} and not (tmp_path / "eval.json.tmp").exists()


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names a file descriptor's path through /proc")
def test_write_atomic_flushes_the_file_before_its_rename_and_the_folder_after(tmp_path, monkeypatch):
    # what a power loss needs: the new bytes on disk before the rename can name them, then the rename itself
    events, real_fsync, real_replace = [], os.fsync, os.replace
    monkeypatch.setattr(rpwd.os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))),
                                                     real_fsync(fd))[1])
    monkeypatch.setattr(rpwd.os, "replace", lambda a, b: (events.append(("replace", str(a))), real_replace(a, b))[1])
    rpwd.save_checkpoint(tmp_path / "checkpoint.pt", {"x": torch.zeros(3)})
    tmp = str(tmp_path / "checkpoint.pt.tmp")
    assert events == [("fsync", tmp), ("replace", tmp), ("fsync", str(tmp_path))]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = rpwd.Agent.world_model_loss

    def flaky(self, b, weights=None):
        calls["n"] += 1
        total, terms, lat, seq = real(self, b, weights)
        return (total * float("nan") if calls["n"] > 25 else total), terms, lat, seq
    monkeypatch.setattr(rpwd.Agent, "world_model_loss", flaky)
    cfg = smoke_cfg(tmp_path, train__env_steps=400, train__ckpt_every=10)
    with pytest.raises(rpwd.RpwdError, match="non-finite loss"):
        rpwd.train(cfg)
    ck = rpwd.load_checkpoint(rpwd.run_dir(cfg) / "checkpoint.pt")
    assert ck["state"]["updates"] == 20 and not ck["state"]["finished"]


def test_corrupt_and_mismatched_checkpoints_are_refused(smoke_teacher, tmp_path):
    bad = tmp_path / "lane" / "dense" / "seed0"
    bad.mkdir(parents=True)
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint at all")
    r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path))
    assert r.returncode == 2 and "corrupt checkpoint" in r.stderr and "Traceback" not in r.stderr
    assert (bad / "checkpoint.pt").read_bytes() == b"not a checkpoint at all"  # not overwritten
    r = cli("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path))
    assert r.returncode == 2 and "corrupt checkpoint" in r.stderr
    teacher = smoke_teacher / "lane" / "dense" / "seed0" / "checkpoint.pt"
    r = cli("--stage", "student", "--method", "sparse_d", "--task", "overtake", "--preset", "smoke",
            "--out", str(tmp_path / "o"), "--teacher", str(teacher))
    assert r.returncode == 2 and "task 'lane'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = cli("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path / "o"),
            "--teacher", str(teacher), "--set", "model.deter=48")
    assert r.returncode == 2 and "deter 32 (teacher) vs 48 (student)" in r.stderr
    assert not (tmp_path / "o").exists()  # a refused teacher leaves no empty run directory


def test_checkpoint_from_other_networks_is_refused_in_one_line(smoke_teacher, tmp_path):
    ck = torch.load(smoke_teacher / "lane" / "dense" / "seed0" / "checkpoint.pt", weights_only=True)
    ck["agent"]["actor.net.0.weight"] = ck["agent"]["actor.net.0.weight"][:, :-1]  # as if the kit's nets changed
    rd = tmp_path / "lane" / "dense" / "seed0"
    rd.mkdir(parents=True)
    torch.save(ck, rd / "checkpoint.pt")
    r = cli("--stage", "eval", "--run", str(rd), "--episodes", "1")
    assert r.returncode == 2 and "does not fit this version's networks" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = cli("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path / "s"),
            "--teacher", str(rd / "checkpoint.pt"))
    assert r.returncode == 2 and "does not fit this version's networks" in r.stderr


def test_teacher_given_as_a_run_directory_reads_its_best_and_its_final_weights_say_so(smoke_teacher, tmp_path, capsys):
    rd = tmp_path / "lane" / "dense" / "seed0"
    shutil.copytree(smoke_teacher / "lane" / "dense" / "seed0", rd)
    cfg = lambda t: rpwd.load_config("smoke", "lane", "sparse_d", {"teacher": str(t)})
    assert rpwd.teacher_path(cfg(rd)) == rd / "checkpoint.pt"  # no best.pt: the run's only agent
    shutil.copy(rd / "checkpoint.pt", rd / "best.pt")  # as train.keep_best leaves it
    assert rpwd.teacher_path(cfg(rd)) == rd / "best.pt"
    assert rpwd.teacher_path(rpwd.load_config("smoke", "lane", "sparse_d", {"out": str(tmp_path)})) == rd / "best.pt"
    capsys.readouterr()
    assert rpwd.load_teacher(cfg(rd)).source["path"] == str(rd / "best.pt") and capsys.readouterr().err == ""
    assert rpwd.load_teacher(cfg(rd / "checkpoint.pt")).source["path"] == str(rd / "checkpoint.pt")  # as asked
    err = capsys.readouterr().err
    assert "final weights" in err and "best.pt" in err and len(err.strip().splitlines()) == 1
    # a teacher whose run stopped part-way (killed, or still training): read, with a note, and argv.json says so
    assert rpwd.load_teacher(cfg(rd)).source["run_finished"] is True
    ck = rpwd.load_checkpoint(rd / "checkpoint.pt")
    ck["state"]["finished"] = False
    rpwd.save_checkpoint(rd / "checkpoint.pt", ck)
    capsys.readouterr()
    assert rpwd.load_teacher(cfg(rd)).source["run_finished"] is False  # best.pt's run, read from checkpoint.pt
    err = capsys.readouterr().err
    assert f"the teacher's run {rd} has not finished (env step {ck['state']['step']} of 300)" in err
    assert len(err.strip().splitlines()) == 1
    (rd / "checkpoint.pt").unlink()  # a best.pt on its own: its run's progress is unknown, so no note
    assert rpwd.load_teacher(cfg(rd / "best.pt")).source["run_finished"] is None and capsys.readouterr().err == ""


def test_a_teacher_given_to_a_method_that_reads_none_is_refused(tmp_path):
    for args in (("--stage", "student", "--method", "sparse", "--teacher", "x.pt"),
                 ("--stage", "teacher", "--set", "teacher=x.pt")):
        r = cli(*args, "--preset", "smoke", "--out", str(tmp_path))
        assert r.returncode == 2 and "reads no teacher" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "lane").exists()  # refused before any run directory is made
    with pytest.raises(rpwd.RpwdError, match="reads no teacher"):  # rpwd.train's callers (API, matrix) too
        rpwd.load_config("smoke", "lane", "sparse_her", {"teacher": "x.pt"})


def test_distillation_without_a_teacher_names_the_command(tmp_path):
    r = cli("--stage", "student", "--method", "sparse_d", "--preset", "smoke", "--out", str(tmp_path))
    assert r.returncode == 2 and "python rpwd.py --stage teacher --task lane --preset smoke --seed 0" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # nor an empty run directory


def test_repeated_set_flags_all_apply():
    args = rpwd.parse_args(["--stage", "teacher", "--task", "lane", "--preset", "smoke", "--set", "train.threads=1",
                            "--set", "train.env_steps=400", "model.deter=24"])
    cfg = rpwd.config_from_args(args, "dense")
    assert (cfg.train.threads, cfg.train.env_steps, cfg.model.deter) == (1, 400, 24)


def test_load_config_takes_overrides_nested_dotted_or_as_set_strings():
    # the API's overrides: a nested dict, --set's dotted keys in a dict, or --set's strings in a list or tuple
    for overrides in ({"train": {"env_steps": 5000}, "seed": 3}, {"train.env_steps": 5000, "seed": 3},
                      ["train.env_steps=5000", "seed=3"], ("train.env_steps=5000", "seed=3")):
        cfg = rpwd.load_config("smoke", overrides=overrides)
        assert (cfg.train.env_steps, cfg.train.prefill, cfg.seed) == (5000, 150, 3), overrides
    cfg = rpwd.load_config("smoke", overrides={"train.env_steps": 5000, "train": {"prefill": 100}})
    assert (cfg.train.env_steps, cfg.train.prefill) == (5000, 100)  # both spellings of one block merge
    with pytest.raises(rpwd.RpwdError, match="unknown config key 'train.nope'"):
        rpwd.load_config("smoke", overrides={"train.nope": 1})
    with pytest.raises(rpwd.RpwdError, match="overrides must be a dict or a list of 'key=value' strings, got str"):
        rpwd.load_config("smoke", overrides="train.env_steps=5000")


def test_cli_rejects_unknown_keys_and_types(tmp_path):
    for sets, needle in ((["train.nope=1"], "train.nope"), (["train.batch_size=big"], "wants int"),
                         (["method_cfg.reward=shaped"], "dense, sparse"), (["distill.deter_norm=l2"], "mean, sum")):
        r = cli("--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path), "--set", *sets)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_counts_out_of_range_are_refused():
    for key in ("envs", "eval_per_route"):
        with pytest.raises(rpwd.RpwdError, match=f"train.{key} must be >= 1, got 0"):
            rpwd.load_config("smoke", overrides=[f"train.{key}=0"])
    # every bounded knob refuses -1 (each bound is at or above 0), by name, before any training starts
    for key in rpwd.CONFIG_BOUNDS:
        with pytest.raises(rpwd.RpwdError, match=f"^{re.escape(key)} must be "):
            rpwd.load_config("smoke", overrides=[f"{key}=-1"])
    # the values that once ran into a traceback (a modulo by zero, an empty stack, a bad scatter index, a view the
    # encoder cannot halve to 4 x 4) or trained on nonsense, each at the edge of its range
    for sets, needle in ((["train.eval_episodes=0"], "train.eval_episodes must be >= 1"),
                         (["train.horizon=0"], "train.horizon must be >= 1"),
                         (["train.log_every=0"], "train.log_every must be >= 1"),
                         (["train.ckpt_every=0"], "train.ckpt_every must be >= 1"),
                         (["model.bins=1"], "model.bins must be >= 2"),
                         (["train.gamma=1.5"], r"train.gamma must be in \[0, 1\], got 1.5"),
                         (["train.wm_lr=0"], "train.wm_lr must be > 0, got 0.0"),
                         (["train.wm_lr=nan"], "train.wm_lr must be > 0, got nan"),
                         (["env.bev_size=48"], "env.bev_size must be a power of two >= 8"),
                         (["env.bev_size=4"], "env.bev_size must be a power of two >= 8"),
                         (["train.seq_len=500"], r"would make no update: .* = 0.60"),  # 150 x 8 / (4 x 500)
                         (["train.prefill=300"], "would make no update"),
                         # a replay ring per env that cannot hold one sequence, or a first update before it holds
                         # one (the smoke preset: 1 env, 4 x 8 steps an update at ratio 8, so round ceil(prefill + 4))
                         (["train.replay_capacity=7"], "7 steps per env over train.envs 1, fewer than one sequence"),
                         (["train.prefill=2"], r"first update would come after 6 steps of each env, .* at least 7"),
                         (["train.prefill=0"], "first update would come after 4 steps of each env")):
        with pytest.raises(rpwd.RpwdError, match=needle):
            rpwd.load_config("smoke", overrides=sets)
    for preset in ("smoke", "cpu", "paper"):  # and every shipped block is within range
        for task in rpwd.TASKS:
            for method in rpwd.METHODS:
                rpwd.load_config(preset, task, method)
    rpwd.load_config("smoke", overrides=["train.gamma=1", "model.layers=0", "env.bev_size=8", "train.replay_capacity=8"])
    rpwd.load_config("smoke", overrides=["train.prefill=3"])  # round 7: the reset frame and 7 steps, one sequence
    rpwd.load_config("smoke", overrides=["train.prefill=0", "train.train_ratio=1"])  # no prefill, first update at 32
    steps = rpwd.load_config("smoke", overrides=["train.env_steps=5e2"]).train.env_steps  # a whole float is an int
    assert steps == 500 and type(steps) is int
    with pytest.raises(rpwd.RpwdError, match="'train.env_steps' wants int, got 300.5"):
        rpwd.load_config("smoke", overrides=["train.env_steps=300.5"])


def test_train_checks_a_config_changed_in_code(tmp_path):
    cfg = rpwd.load_config("smoke", overrides=[f"out={tmp_path}"])
    cfg.train.batch_size = 0  # as a notebook might, after load_config checked it
    with pytest.raises(rpwd.RpwdError, match="train.batch_size must be >= 1, got 0"):
        rpwd.train(cfg)
    assert list(tmp_path.iterdir()) == []  # before any run directory
    with pytest.raises(rpwd.RpwdError, match=r"train.scripted_envs must be in \[0, train.envs - 1\] = \[0, 0\]"):
        rpwd.load_config("smoke", overrides=["train.scripted_envs=1"])  # the smoke preset steps one env


def test_eval_stage_and_video(smoke_teacher):
    rd = smoke_teacher / "lane" / "dense" / "seed0"
    r = cli("--stage", "eval", "--run", str(rd), "--episodes", "2", "--video")
    assert r.returncode == 0, r.stderr[-2000:]
    # a progress line over every episode: 2 a split (train, test), sampled and greedy
    assert "eval dense lane seed0 [####################] 8/8 episodes" in r.stderr, r.stderr[-2000:]
    ev = json.loads((rd / "eval.json").read_text())
    assert set(ev["splits"]) == {"train", "test"}
    assert ev["success_rule"] == "within 2 m of the route end, no collision"  # which rule made the numbers
    for block in ev["splits"].values():
        assert {"success", "coll_per_km", "lane_inv_per_km", "off_centre"} <= set(block["aggregate"])
        assert block["routes"]
    assert list(rd.glob("video_*.mp4"))
    n_routes = len(rpwd.make_routes("lane", "train"))
    # --route picks the video's route (it used to be ignored); one past the split fails before the evaluation
    stamp = (rd / "eval.json").stat().st_mtime
    assert rpwd.main(["--stage", "eval", "--run", str(rd), "--video", "--route", str(n_routes)]) == 2
    assert (rd / "eval.json").stat().st_mtime == stamp and not (rd / f"video_train_{n_routes}.mp4").exists()
    assert rpwd.write_video(rd, "test", 3) == rd / "video_test_3.mp4" and (rd / "video_test_3.mp4").stat().st_size
    # the default: every route the run's train.eval_per_route times (smoke: once, the cpu preset 5), two policies
    assert rpwd.load_config("smoke").train.eval_per_route == 1 and rpwd.load_config("cpu").train.eval_per_route == 5
    for per_route, want in ((None, 1), (2, 2)):
        ev = rpwd.evaluate(rd, split="train", per_route=per_route)
        block = ev["splits"]["train"]
        assert ev["per_route"] == want
        assert block["aggregate"]["episodes"] == len(block["greedy_episodes"]) == want * n_routes
        assert all(r["episodes"] == want for r in block["routes"].values()) and len(block["routes"]) == n_routes
        assert 0.0 <= block["aggregate"]["greedy_success"] <= 100.0


def test_evaluation_reports_the_critics_calibration():
    cfg = smoke_cfg(train__gamma=0.9)
    # its own seed: from whatever state earlier tests leave, about 1 init in 20 gives a critic with |V(s0)| < 1e-3
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    with torch.no_grad():  # a critic that is not flat: its value depends on the state
        agent.critic[-1].weight.normal_(0.0, 0.5)
    env = rpwd.make_env("lane", "train", "dense", **vars(cfg.env))
    torch.manual_seed(3)
    ep = rpwd.run_policy_episodes([env], agent, [(0, 5)], greedy=False)[0]
    r = [i["reward_dense"] for i in ep["infos"][1:]]
    assert ep["disc_return"] == pytest.approx(sum(0.9 ** t * x for t, x in enumerate(r)), rel=1e-6)
    torch.manual_seed(3)  # the same first step by hand: the posterior of the reset observation, then the critic
    obs, _ = rpwd.make_env("lane", "train", "dense", **vars(cfg.env)).reset(seed=5, options={"route": 0})
    _, (deter, stoch, _) = agent.act(rpwd.stack_obs([obs]), None, np.array([True]))
    with torch.no_grad():
        v0 = float(agent.twohot.decode(agent.critic(rpwd.feat_of(deter, stoch)))[0]) / cfg.train.reward_scale
    assert ep["value_t0"] == pytest.approx(v0, rel=1e-5) and abs(v0) > 1e-3
    agg = rpwd.aggregate([{**rpwd.episode_metrics(ep["infos"]), **ep}])
    assert (agg["value_t0"], agg["disc_return"]) == (ep["value_t0"], ep["disc_return"])


def test_evaluation_reports_the_models_along_the_episode():
    cfg = smoke_cfg(train__gamma=0.9)
    torch.manual_seed(0)  # its own init: the kerb ending and the reward head's guard below hold for this one
    agent = rpwd.Agent(cfg)
    with torch.no_grad():  # critic and reward head that depend on the state
        agent.critic[-1].weight.normal_(0.0, 0.5)
        agent.wm.reward[-1].weight.normal_(0.0, 0.5)
    torch.manual_seed(4)
    ep = rpwd.run_policy_episodes([rpwd.make_env("lane", "train", "dense", **vars(cfg.env))], agent, [(0, 6)])[0]
    torch.manual_seed(4)  # the same greedy episode by hand, the critic and reward head on every posterior
    env = rpwd.make_env("lane", "train", "dense", **vars(cfg.env))
    obs, _ = env.reset(seed=6, options={"route": 0})
    state, first, values, preds, rewards, done = None, np.array([True]), [], [], [], False
    while not done:
        a, state = agent.act(rpwd.stack_obs([obs]), state, first, greedy=True)
        with torch.no_grad():  # in env reward units, as the evaluation reports them
            feat = rpwd.feat_of(state[0], state[1])
            values.append(float(agent.twohot.decode(agent.critic(feat))[0]) / cfg.train.reward_scale)
            if not first[0]:
                preds.append(float(agent.twohot.decode(agent.wm.reward(feat))[0]) / cfg.train.reward_scale)
        first = np.array([False])
        obs, r, term, trunc, _ = env.step(int(a[0]))
        rewards.append(r)
        done = term or trunc
    with torch.random.fork_rng(devices=[]):  # and on the last observation
        _, (d, z, _) = agent.act(rpwd.stack_obs([obs]), state, first, greedy=True)
    with torch.no_grad():
        preds.append(float(agent.twohot.decode(agent.wm.reward(rpwd.feat_of(d, z)))[0]) / cfg.train.reward_scale)
        cont = float(torch.sigmoid(agent.wm.cont(rpwd.feat_of(d, z)))[0])
        crash = float(rpwd.symexp(agent.decode(rpwd.feat_of(d, z))[1][0, 0]))  # the latent's collision flag
    assert len(rewards) > 2 and len(preds) == len(rewards)
    assert term and not trunc  # it ended on a terminal step (the kerb): the heads' calibration there is reported
    assert ep["terminal_reward_pred"] == pytest.approx(preds[-1], rel=1e-5)
    assert ep["terminal_reward_seen"] == pytest.approx(rewards[-1], rel=1e-6) and ep["terminal_cont"] == pytest.approx(cont)
    to_go = [sum(0.9 ** k * x for k, x in enumerate(rewards[t:])) for t in range(len(rewards))]
    assert ep["value_mean"] == pytest.approx(np.mean(values), rel=1e-5)
    assert ep["return_to_go_mean"] == pytest.approx(np.mean(to_go), rel=1e-6)
    assert ep["reward_pred"] == pytest.approx(np.mean(preds), rel=1e-5) and abs(ep["reward_pred"]) > 1e-3
    assert ep["reward_seen"] == pytest.approx(np.mean(rewards), rel=1e-6)
    agg = rpwd.aggregate([{**rpwd.episode_metrics(ep["infos"]), **ep}])
    assert agg["reward_pred"] == ep["reward_pred"] and agg["return_to_go_mean"] == ep["return_to_go_mean"]
    assert agg["terminal_steps"] == 1 and agg["terminal_cont"] == ep["terminal_cont"]
    assert obs["flags"][0] == 1.0 and ep["terminal_crash_seen"] == 1.0  # a crash: the latent's flag is reported
    assert ep["terminal_crash_pred"] == pytest.approx(crash, rel=1e-5, abs=1e-7)
    assert agg["crash_steps"] == 1 and agg["crash_flag_pred"] == ep["terminal_crash_pred"]
    cut = {k: v for k, v in ep.items() if not k.startswith("terminal_")}  # an episode the time limit ended
    assert "terminal_steps" not in rpwd.aggregate([{**rpwd.episode_metrics(ep["infos"]), **cut}])


def test_matrix_skips_finished_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(rpwd, "MATRIX_METHODS", ("sparse",))
    monkeypatch.setattr(rpwd, "ABLATIONS", ())
    sets = ["train.env_steps=160", "train.prefill=100", "train.eval_every=1000", "train.eval_episodes=1"]
    rpwd.matrix("smoke", seeds=[0], tasks=["lane"], out=str(tmp_path / "runs"), results=str(tmp_path / "res"), overrides=sets)
    cks = sorted((tmp_path / "runs").glob("*/*/seed0/checkpoint.pt"))
    assert [p.parent.parent.name for p in cks] == ["dense", "sparse"]
    assert all((p.parent / "curves.png").exists() for p in cks)  # each cell's record as --stage eval leaves it
    mtimes = [p.stat().st_mtime for p in cks]
    summary = rpwd.matrix("smoke", seeds=[0], tasks=["lane"], out=str(tmp_path / "runs"), results=str(tmp_path / "res"),
                          overrides=sets)
    assert [p.stat().st_mtime for p in cks] == mtimes  # nothing retrained
    log = [json.loads(l) for l in (tmp_path / "runs" / "matrix_log.jsonl").read_text().splitlines()]
    assert [(r["method"], r["rc"]) for r in log] == [("dense", 0), ("sparse", 0)]  # the skips are not cell runs
    # both cells are reported: the teacher in the summary, the 160-step sparse student (it never met its goal)
    # as void in the tables
    valid, void = rpwd.evaluated_runs(tmp_path / "runs")
    assert set(summary["lane"]) == {"dense"} and [rd.parent.name for rd in valid] == ["dense"]
    assert [rd.parent.name for rd in void] == ["sparse"]
    assert "- lane / Sparse / seed0: never met its goal" in (tmp_path / "res" / "tables.md").read_text()


def _losses(rd):
    rows = rpwd.metrics_rows(rd)
    return [{k: v for k, v in r.items() if k.startswith(("wm/", "ac/"))} for r in rows]


def test_matrix_jobs_run_cells_in_parallel_with_the_serial_losses(tmp_path, monkeypatch):
    monkeypatch.setattr(rpwd, "MATRIX_METHODS", ("sparse",))
    monkeypatch.setattr(rpwd, "ABLATIONS", ())
    sets = ["train.env_steps=160", "train.prefill=100", "train.eval_every=1000", "train.eval_episodes=1"]
    a, b = tmp_path / "jobs", tmp_path / "serial"
    rpwd.matrix("smoke", seeds=[0, 1], tasks=["lane"], out=str(a), results=str(tmp_path / "ra"), overrides=sets, jobs=2)
    rpwd.matrix("smoke", seeds=[0, 1], tasks=["lane"], out=str(b), results=str(tmp_path / "rb"),
                overrides=sets + ["train.threads=1"])  # what each of the two jobs ran with on this 2-core box
    for cell in ("dense/seed0", "dense/seed1", "sparse/seed0", "sparse/seed1"):
        assert _losses(a / "lane" / cell) == _losses(b / "lane" / cell) != []
        assert (a / "lane" / cell / "log.txt").exists() and (a / "lane" / cell / "eval.json").exists()
    log = {(r["method"], r["seed"]): r for r in map(json.loads, (a / "matrix_log.jsonl").read_text().splitlines())}
    assert all(r["rc"] == 0 and r["jobs"] == 2 for r in log.values()) and len(log) == 4
    for seed in (0, 1):  # a student starts only once its own teacher is done
        assert log[("sparse", seed)]["start"] >= log[("dense", seed)]["end"]
    assert log[("dense", 1)]["start"] < log[("dense", 0)]["end"]  # the two teachers ran at the same time
    argv = json.loads((a / "lane" / "sparse" / "seed1" / "argv.json").read_text())["argv"]
    assert argv[:9] == ["rpwd.py", "--stage", "student", "--method", "sparse", "--task", "lane", "--preset", "smoke"]
    assert rpwd.config_from_args(rpwd.parse_args(argv[1:]), "sparse").seed == 1  # the cell as one CLI command


def test_matrix_refuses_a_bad_plan_before_any_cell(tmp_path):
    out, res = tmp_path / "runs", tmp_path / "res"
    for kw, needle in ((dict(methods=["sparse_dd"]), "unknown matrix method 'sparse_dd'"),
                       (dict(tasks=["merge"]), "unknown matrix task 'merge'"),
                       (dict(tasks=["overtake"], methods=["sparse_init"]), "sparse_init has no cell on task.s. overtake"),
                       (dict(seeds=[]), "the matrix has no cell"),
                       (dict(seeds=[0, -1]), "seed must be >= 0, got -1"),
                       # valid for the teachers, but HER's 101 sequences a batch make no update in 10 steps: the
                       # matrix used to train all six teachers before its first HER cell failed
                       (dict(overrides=["her.k=100", "train.env_steps=160"]), "would make no update")):
        with pytest.raises(rpwd.RpwdError, match=needle):
            rpwd.matrix("smoke", out=str(out), results=str(res), **kw)
    assert list(tmp_path.iterdir()) == []  # refused before any directory


def test_api_takes_one_task_method_or_seed_alone_and_refuses_what_it_cannot_run(tmp_path):
    # a name alone is that one, as on the CLI: "lane" used to run as the tasks 'l', 'a', 'n', 'e' (refused as
    # "unknown task 'l'") and seeds=3 was a TypeError
    assert rpwd.matrix_plan(seeds=3, tasks="lane", methods="sparse") == [("lane", "dense", 3), ("lane", "sparse", 3)]
    assert rpwd.matrix_plan(3, "lane", "sparse") == rpwd.matrix_plan([3], ["lane"], ["sparse"])
    assert rpwd.matrix_plan(np.int64(3), "lane", "sparse") == rpwd.matrix_plan(3, "lane", "sparse")  # numpy's too
    with pytest.raises(rpwd.RpwdError, match="matrix method sparse_init has no cell on task.s. overtake"):
        rpwd.matrix("smoke", tasks="overtake", methods="sparse_init", out=str(tmp_path / "runs"))
    assert list(rpwd.explore("overtake", episodes=1)["tasks"]) == ["overtake"]
    with pytest.raises(rpwd.RpwdError, match="train.. takes a Config, e.g. rpwd.load_config.*not str 'cfg'"):
        rpwd.train("cfg")  # was an AttributeError
    with pytest.raises(rpwd.RpwdError, match="bench collect envs must be >= 1, got 0"):
        rpwd.bench_collect("smoke", n_envs=(0,))  # was an IndexError after the agent was built
    # what the CLI checked and the API did not: each was a traceback from deep inside (a ZeroDivisionError, an
    # IndexError, gymnasium's seed error, a FileNotFoundError) or, for rtol, a comparison that read nothing as equal
    for call, needle in ((lambda: rpwd.make_env("lane", bev_size=0), "env.bev_size must be >= 1, got 0"),
                         (lambda: rpwd.make_env("overtake", control_hz=0), "env.control_hz must be > 0, got 0"),
                         (lambda: rpwd.render_strip("lane", "train", n_frames=0), "render frames must be >= 1, got 0"),
                         (lambda: rpwd.evaluate(tmp_path, seed=-1), "evaluation seed must be >= 0, got -1"),
                         (lambda: rpwd.compare_runs(tmp_path, tmp_path, rtol=-1), "rtol must be a relative difference"),
                         (lambda: rpwd.plot_run(tmp_path / "nope"), "nope is not a run directory .no metrics.jsonl."),
                         (lambda: rpwd.metrics_rows(tmp_path / "nope"), "nope is not a run directory")):
        with pytest.raises(rpwd.RpwdError, match=needle):
            call()
    assert list(tmp_path.iterdir()) == []


def test_matrix_cli_writes_its_report_where_results_says(tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(rpwd, "matrix", lambda *a, **k: seen.update(k))
    assert rpwd.main(["--stage", "matrix", "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "res")]) == 0
    assert (seen["out"], seen["results"]) == (str(tmp_path / "runs"), str(tmp_path / "res"))
    assert rpwd.main(["--stage", "matrix"]) == 0 and seen["results"] == "results"  # the default: results/ beside rpwd.py


def _pids_naming(text: str) -> list[int]:
    """Live processes whose command line holds `text` (Linux /proc), zombies excluded."""
    pids = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and text in (d / "cmdline").read_text() and " Z " not in (d / "stat").read_text():
                pids.append(int(d.name))
        except OSError:
            pass
    return pids


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads /proc")
def test_stopping_the_matrix_stops_its_cells(tmp_path):
    import signal
    import time
    out = tmp_path / "runs"
    parent = subprocess.Popen([sys.executable, str(ROOT / "rpwd.py"), "--stage", "matrix", "--preset", "smoke",
                               "--tasks", "lane", "--seeds", "0", "1", "--methods", "sparse", "--jobs", "2",
                               "--out", str(out), "--set", "train.env_steps=100000"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs = [out / "lane" / "dense" / f"seed{s}" / "log.txt" for s in (0, 1)]
    metrics = [log.with_name("metrics.jsonl") for log in logs]
    deadline = time.time() + 180
    while time.time() < deadline and not all(_updating_past(m.parent) for m in metrics):
        time.sleep(0.5)
    cells = [p for p in _pids_naming(str(out)) if p != parent.pid]
    assert len(cells) == 2  # both teachers are training
    parent.send_signal(signal.SIGTERM)
    _, err = parent.communicate(timeout=120)
    assert parent.returncode == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("rpwd: interrupted")
    assert [p for p in cells if p in _pids_naming(str(out))] == []  # no orphan keeps training
    rows = [json.loads(l) for l in (out / "matrix_log.jsonl").read_text().splitlines()]
    assert sorted((r["method"], r["seed"]) for r in rows) == [("dense", 0), ("dense", 1)]
    assert all(r["rc"] == 130 for r in rows)  # recorded as stopped, not done, with the CLI's code
    for log in logs:  # each cell says what the CLI says, and the matrix command resumes it
        assert "Traceback" not in log.read_text()
        assert "rpwd: interrupted; the last checkpoint is kept, rerun the same command to resume" in log.read_text()


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads /proc")
def test_stopping_a_one_job_matrix_logs_its_cell_as_stopped(tmp_path):
    import signal
    import time
    out = tmp_path / "runs"
    with open(tmp_path / "stdout.txt", "w") as f:
        parent = subprocess.Popen([sys.executable, str(ROOT / "rpwd.py"), "--stage", "matrix", "--preset", "smoke",
                                   "--tasks", "lane", "--seeds", "0", "--methods", "sparse", "--jobs", "1",
                                   "--out", str(out), "--set", "train.env_steps=100000"],
                                  cwd=ROOT, stdout=f, stderr=subprocess.PIPE, text=True)
        metrics = out / "lane" / "dense" / "seed0" / "metrics.jsonl"
        deadline = time.time() + 180
        while time.time() < deadline and not (metrics.exists() and metrics.read_text().strip()):
            time.sleep(0.5)
        parent.send_signal(signal.SIGTERM)  # what `kill` sends a matrix left running in the background
        _, err = parent.communicate(timeout=120)
    assert parent.returncode == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("rpwd: interrupted")
    rows = [json.loads(l) for l in (out / "matrix_log.jsonl").read_text().splitlines()]
    assert [(r["method"], r["seed"], r["rc"], r["jobs"]) for r in rows] == [("dense", 0, 130, 1)]
    assert rows[0]["end"] > rows[0]["start"]


def test_notebook_runs_top_to_bottom(tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient
    monkeypatch.setenv("RPWD_SMOKE", "1")
    monkeypatch.setenv("RPWD_OUT", str(tmp_path))
    nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
    for c in nb.cells:  # a copy, run in smoke mode: the committed cpu-preset outputs are never overwritten
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    images = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {}))
    assert images >= 6


def test_a_failing_notebook_cell_is_one_line_and_leaves_the_file(tmp_path, capsys):
    import nbformat
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1"),
                                         nbformat.v4.new_code_cell("raise ValueError('no teacher here')")])
    path = tmp_path / "nb.ipynb"
    nbformat.write(nb, path)
    before = path.read_text()
    with pytest.raises(rpwd.RpwdError, match=r"^a cell of nb.ipynb failed \(ValueError: no teacher here\); nb.ipynb is "
                                             r"unchanged and runs/ keeps what trained"):
        rpwd.run_notebook(path, timeout=120)
    assert path.read_text() == before
    assert rpwd.main(["--stage", "notebook", "--preset", "smoke"]) == 2  # the notebook picks its own preset
    assert "takes no --preset, --set or --out; RPWD_SMOKE=1" in capsys.readouterr().err


def test_committed_notebook_shows_its_outputs():
    import nbformat
    path = ROOT / "tutorial.ipynb"
    nb = nbformat.read(path, as_version=4)
    assert path.stat().st_size <= 2_000_000
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 6
    assert not any("smoke" in "".join(o.get("text", "")) for o in outputs)  # cpu-preset outputs, not smoke ones
    assert not any(o.get("output_type") == "error" for o in outputs)


# ----------------------------------------------------------------------------------------------------
# Tasks a sparse student can meet: route lengths, overtake success, exploration
# ----------------------------------------------------------------------------------------------------


def test_lane_routes_have_the_authors_goal_distances():
    train, test = rpwd.make_routes("lane", "train"), rpwd.make_routes("lane", "test")
    assert len(train) >= 10 and len(test) >= 9
    assert all(50.0 <= r.length <= 75.0 for r in train + test)
    kinds = [r.kind for r in test]
    assert all(kinds.count(k) >= 3 for k in ("multi-turn", "single-turn", "straight"))
    assert all(r.curvature_stats()["turns"] >= 2 for r in test if r.kind == "multi-turn")


def test_overtake_success_without_and_with_the_overtake():
    for split in rpwd.SPLITS:
        env = rpwd.make_env("overtake", split, "sparse")
        follow = rpwd.run_episode(env, lambda o, i: rpwd.scripted_follow_action(i), route=0, seed=0)
        last = follow["infos"][-1]
        assert follow["success"] and not last["overtaken"] and not last["exceed"] and follow["return"] == 1.0
        assert last["lead_gap"] > 0  # it is still behind the lead at the goal
        full = rpwd.run_episode(env, lambda o, i: rpwd.scripted_overtake_action(i), route=0, seed=0)
        assert full["success"] and full["infos"][-1]["overtaken"]
        assert len(full["infos"]) < 0.7 * len(follow["infos"])  # passing is faster: gamma^T prefers it
        assert len(follow["infos"]) < env.cfg.max_steps  # following still fits in the time limit


def test_overtake_goal_line_counts_in_either_lane():
    """The authors' sparse overtake env pays the ego past the goal line, in either lane of the band: a driver that
    passes and stays in the passing lane (4 m from the goal, outside its 2 m) meets the goal at the line; leaving
    the band does not."""
    env = rpwd.make_env("overtake", "train", "sparse")
    stay = rpwd.run_episode(env, rpwd.overtake_drivers()["pass_and_stay"], route=0, seed=0)
    last = stay["infos"][-1]
    assert stay["success"] and stay["return"] == 1.0 and last["exceed"] and not last["overtaken"]
    assert abs(last["spawn_offset"] - env.cfg.lane_width) < 1.0  # it is in the passing lane at the line
    assert env.routes[0].s_goal <= env.s < env.routes[0].s_goal + 1.0  # it ends at the line, not 2 m past it
    strict = rpwd.make_env("overtake", "train", "sparse", ot_success_needs_overtake=True)
    stay = rpwd.run_episode(strict, rpwd.overtake_drivers()["pass_and_stay"], route=0, seed=0)
    assert not stay["success"] and stay["termination"] == "past_goal"
    # beyond the band's left edge (2 m left of the passing lane) the line is not the goal
    wide = rpwd.run_episode(env, lambda o, i: rpwd.scripted_lane_action(i, offset=i["spawn_offset"] - 7.0),
                            route=0, seed=0)
    assert not wide["success"] and wide["termination"] == "off_band"


def test_stricter_overtake_success_knob():
    env = rpwd.make_env("overtake", "train", "sparse", ot_success_needs_overtake=True)
    follow = rpwd.run_episode(env, lambda o, i: rpwd.scripted_follow_action(i), route=0, seed=0)
    assert not follow["success"] and follow["termination"] == "past_goal" and follow["return"] == 0.0
    full = rpwd.run_episode(env, lambda o, i: rpwd.scripted_overtake_action(i), route=0, seed=0)
    assert full["success"] and full["return"] == 1.0
    # eval.json names the rule its numbers were made under
    assert rpwd.success_rule("overtake", env.cfg).endswith(", the overtake complete")
    assert "overtake" not in rpwd.success_rule("overtake", rpwd.make_env("overtake", "train", "sparse").cfg)


def test_dense_overtake_reward_pays_passing_clearly_more_than_following():
    for split in rpwd.SPLITS:
        env = rpwd.make_env("overtake", split, "dense")
        drivers = rpwd.overtake_drivers()
        for r in range(len(env.routes)):
            full = rpwd.run_episode(env, drivers["full"], route=r, seed=0)["return"]
            # the follower keeps outside the passing window (inside it the passing lane is the lane to keep)
            follow = rpwd.run_episode(env, drivers["follow"], route=r, seed=0)
            ram = rpwd.run_episode(env, drivers["ram"], route=r, seed=0)
            assert follow["termination"] == "success" and ram["termination"] == "collision"
            assert full > 1.3 * follow["return"] and follow["return"] > ram["return"] > 0


def test_scripted_controllers_solve_both_splits_of_both_tasks():
    for task in rpwd.TASKS:
        for split in rpwd.SPLITS:
            assert _success_rate(task, split, lambda o, i: rpwd.scripted_action(task, i), seeds=2) >= 0.8


def test_explore_stage_writes_random_policy_statistics(tmp_path):
    r = cli("--stage", "explore", "--episodes", "4", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    ex = json.loads((tmp_path / "explore.json").read_text())
    assert ex["command"].startswith("python rpwd.py --stage explore") and ex["episodes"] == 4
    for task in rpwd.TASKS:
        for split in rpwd.SPLITS:
            row = ex["tasks"][task][split]
            assert 0.0 <= row["success"] <= 100.0 and sum(row["terminations"].values()) == 4
            assert row["distance_m"]["max"] >= row["distance_m"]["p90"] >= 0 and row["steps"]["mean"] > 0
    assert "overtaken" in ex["tasks"]["overtake"]["train"]
    for split in rpwd.SPLITS:  # the dense reward's audit: the full manoeuvre ranks first, discounted
        audit = ex["reward_audit"][split]
        assert max(audit, key=lambda k: audit[k]["discounted"]) == "full" and audit["full"]["overtaken"] == 100.0
        assert all(a["overtaken"] == 0.0 for k, a in audit.items() if k != "full")
        assert audit["ram"]["success"] == audit["stand_still"]["success"] == 0.0 == audit["stand_still"]["overtaken"]
    md = (tmp_path / "tasks.md").read_text()
    assert "| lane | train | lane-train-0 |" in md and "| overtake | unseen |" in md and "| straddle |" in md
    bad = cli("--stage", "explore", "--episodes", "1", "--task", "lane", "--set", "train.env_steps=5", "--out", str(tmp_path))
    assert bad.returncode == 2 and "only env.*" in bad.stderr and "Traceback" not in bad.stderr


# ----------------------------------------------------------------------------------------------------
# Float32 distribution maths under bf16 autocast
# ----------------------------------------------------------------------------------------------------


def _peaked_actor(cfg, hot=4, logit=20.0):
    """A smoke agent whose actor puts 99% (plus the 1% unimix floor) on one action whatever the state."""
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    head = agent.actor.net[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()
        head.bias[hot] = logit
    return agent


def test_bf16_sampling_keeps_the_float32_action_frequencies():
    cfg = smoke_cfg(train__bf16="true", train__horizon=4)
    agent = _peaked_actor(cfg, hot=4)
    assert agent.bf16
    n = 25_000
    deter, stoch = agent.wm.rssm.initial(n)
    with torch.no_grad(), agent._autocast():
        probs = agent.actor(rpwd.feat_of(deter[:1], stoch[:1])).exp()[0]
        torch.manual_seed(1)
        _, acts, _ = agent.imagine(deter, stoch)
    assert probs.dtype == torch.float32
    freq = torch.bincount(acts.flatten(), minlength=10).double() / acts.numel()
    p = probs.double()
    sigma = (p * (1 - p) / acts.numel()).sqrt()
    assert torch.all((freq - p).abs() < 5 * sigma + 1e-6), (freq, p)
    assert freq[3] > 0 and freq[9] > 0  # classes on both sides of the argmax are drawn


def test_imagined_discount_stays_float32_under_bf16():
    cfg = smoke_cfg(train__bf16="true")
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    with torch.no_grad():
        agent.wm.cont[-1].weight.zero_()
        agent.wm.cont[-1].bias.fill_(30.0)  # P(continue) = 1 - 1e-13
    feats = torch.randn(6, 5, agent.wm.feat_dim)
    with torch.no_grad(), agent._autocast():
        tg = agent.imagined_targets(feats, torch.ones(5))
    for k in ("reward", "disc", "value", "ret", "weight"):
        assert tg[k].dtype == torch.float32, k
    assert torch.allclose(tg["disc"], torch.full_like(tg["disc"], 0.997), rtol=0, atol=1e-7)
    assert torch.allclose(tg["weight"][-1], torch.full((5,), 0.997 ** 4), rtol=1e-6)


def test_return_scale_comes_from_the_starts_a_loss_uses():
    """Starts a HER mask drops (mask 0) do not set the return scale; with every start kept it is the plain
    5th-95th percentile of all the imagined returns, as before."""
    cfg = smoke_cfg()
    torch.manual_seed(0)
    agent = rpwd.Agent(cfg)
    feats = torch.randn(6, 8, agent.wm.feat_dim)
    with torch.no_grad():
        logits = agent.critic(feats).clone()
        logits[:, 4:] = -50.0
        logits[:, 4:, -1] = 50.0  # the masked starts' values sit at the top bin: returns of ~5e8
    keep = torch.tensor([True] * 4 + [False] * 4)
    d = cfg.train.retnorm_decay
    for in_scale, cols in ((keep, slice(0, 4)), (None, slice(0, 8)), (torch.ones(8, dtype=torch.bool), slice(0, 8))):
        agent.retnorm.zero_()
        tg = agent.imagined_targets(feats, torch.ones(8), logits, in_scale)
        want = torch.quantile(tg["ret"][:, cols].flatten(), torch.tensor([0.05, 0.95]))
        assert torch.allclose(agent.retnorm, (1 - d) * want, rtol=1e-6), (in_scale, agent.retnorm, want)
    agent.retnorm.zero_()
    agent.imagined_targets(feats, torch.ones(8), logits, keep)
    assert agent.retnorm[1] < 1e4  # the masked starts' huge returns are out of it


def test_two_hot_round_trips_in_float32_under_autocast():
    th = rpwd.TwoHot(255)
    x = torch.tensor([-731.3, -2.71, 0.0, 0.37, 12.5, 333.0, 9876.5])
    logits = torch.log(th.encode(x) + 1e-30)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        back = th.decode(logits)
        low = logits.to(torch.bfloat16)  # a head's bf16 output: the maths after it must still be float32
        dec, ref = th.decode(low), rpwd.symexp((low.float().softmax(-1) * th.bins).sum(-1))
        loss = th.loss(low, x)
    assert back.dtype == dec.dtype == loss.dtype == torch.float32
    assert torch.allclose(back, x, rtol=1e-4, atol=1e-5)
    assert torch.allclose(dec, ref, rtol=1e-6, atol=1e-6)


def test_initial_stochastic_state_is_the_one_hot_prior_mode():
    cfg = smoke_cfg()
    torch.manual_seed(0)
    rssm = rpwd.Agent(cfg).wm.rssm
    deter, stoch = rssm.initial(3)
    mode = rssm.logits(rssm.prior_net(deter)).argmax(-1)
    assert torch.equal(stoch, torch.nn.functional.one_hot(mode, cfg.model.classes).float())
    assert not stoch.requires_grad


def test_observe_is_the_step_by_step_filter():
    """observe() makes the embedding's share of the posterior layer before its loop and skips the restart
    masking at steps where no sequence restarts; both must leave the filter's values as the plain loop's:
    post_net(cat[h_t, e_t]) and the masking at every step, on the same uniforms."""
    cfg = smoke_cfg()
    torch.manual_seed(0)
    rssm = rpwd.Agent(cfg).wm.rssm
    B, T = 3, 6
    embed = torch.randn(B, T, rssm.post_net[0].in_features - rssm.deter)
    action = torch.nn.functional.one_hot(torch.randint(0, 10, (B, T)), 10).float()
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 3] = True  # one sequence restarts mid-batch; steps 1, 2, 4, 5 hold no restart
    torch.manual_seed(1)
    got = rssm.observe(embed, action, is_first)
    torch.manual_seed(1)
    init_d, init_s = rssm.initial(B)
    deter, stoch, post = init_d, init_s, []
    for t in range(T):
        f = is_first[:, t].float().unsqueeze(-1)
        deter = (1 - f) * deter + f * init_d
        stoch = (1 - f).unsqueeze(-1) * stoch + f.unsqueeze(-1) * init_s
        deter = rssm.deter_step(deter, stoch, action[:, t] * (1 - f))
        post.append(rssm.logits(rssm.post_net(torch.cat([deter, embed[:, t]], -1))))
        stoch = rssm.sample(post[-1])
    assert torch.allclose(got["post"], torch.stack(post, 1), atol=1e-5)
    assert torch.allclose(got["deter"][:, -1], deter, atol=1e-5)
    assert torch.allclose(got["stoch"][:, -1], stoch, atol=1e-5)  # the same one-hot samples

# ----------------------------------------------------------------------------------------------------
# Precision auto-detection, batched collection, time-based checkpoints
# ----------------------------------------------------------------------------------------------------


def test_precision_auto_detection(monkeypatch):
    monkeypatch.setattr(rpwd, "cpu_flags", lambda: {"avx512f", "avx2"})
    assert rpwd.use_bf16("auto") is False and rpwd.use_bf16("true") is True
    assert rpwd.precision_info("auto")["bf16"] is False
    for flag in ("amx_bf16", "avx512_bf16"):
        monkeypatch.setattr(rpwd, "cpu_flags", lambda f=flag: {"avx512f", f})
        assert rpwd.use_bf16("auto") is True and rpwd.use_bf16("false") is False
        assert rpwd.precision_info("auto")["cpu_bf16_flags"] == [flag]
    assert rpwd.Agent(smoke_cfg(train__bf16="auto")).bf16 is True
    with pytest.raises(rpwd.RpwdError, match="auto, true, false"):
        rpwd.load_config("smoke", overrides=["train.bf16=sometimes"])
    assert rpwd.load_config("smoke", overrides=["train.bf16=true"]).train.bf16 == "true"


def _streams(replay):
    return [{k: v[s * replay.cap: s * replay.cap + int(replay.sizes[s])] for k, v in replay.data.items()}
            for s in range(replay.streams)]


def test_batched_collection_fills_one_well_formed_stream_per_env(tmp_path):
    runs = []
    for name in ("a", "b"):
        cfg = smoke_cfg(tmp_path / name, train__envs=3, train__env_steps=360, train__prefill=120,
                        train__eval_every=10_000, train__log_every=120)
        rd = rpwd.train(cfg)
        ck = rpwd.load_checkpoint(rd / "checkpoint.pt")
        replay = rpwd.Replay(cfg.train.replay_capacity, (3, 64, 64), 0, streams=3)
        replay.load_state_dict(ck["replay"])
        rows = rpwd.metrics_rows(rd)
        runs.append((replay, [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]))
    replay = runs[0][0]
    assert ck["state"]["step"] == 360 and sum(replay.sizes) >= 360 + 3
    for st in _streams(replay):
        assert st["is_first"][0] and len(st["is_first"]) >= 120
        ends = np.flatnonzero(st["is_terminal"])
        assert all(st["is_first"][e + 1] for e in ends if e + 1 < len(st["is_first"]))  # a new episode follows
        assert not (st["is_first"] & st["is_terminal"]).any() and st["action"][st["is_first"]].max() == 0
        steps = np.flatnonzero(~st["is_first"])
        moved = np.linalg.norm(np.diff(st["achieved_goal"], axis=0), axis=-1)[steps[1:] - 1]
        assert moved.max() < 2.0  # consecutive steps of one env, never a jump to another env's car
    for k in replay.data:
        assert np.array_equal(runs[0][0].data[k], runs[1][0].data[k]), k  # same seed, same frames
    assert runs[0][1] == runs[1][1]  # and the same losses


def test_scripted_envs_drive_only_the_teachers_first_envs(tmp_path, monkeypatch):
    calls = []

    def driver(task, info, lane_width=4.0):  # a fixed action, so its steps are recognisable in replay
        calls.append(task)
        return 3

    monkeypatch.setattr(rpwd, "scripted_action", driver)
    for method in ("dense", "sparse"):
        cfg = smoke_cfg(tmp_path / method, method=method, train__envs=3, train__env_steps=240, train__prefill=60,
                        train__train_ratio=4, train__eval_every=10_000, train__log_every=120,
                        train__scripted_envs=1, train__scripted_eps=0.0)
        calls.clear()
        rd = rpwd.train(cfg)
        replay = rpwd.Replay(cfg.train.replay_capacity, (3, 64, 64), 0, streams=3)
        replay.load_state_dict(rpwd.load_checkpoint(rd / "checkpoint.pt")["replay"])
        acts = [st["action"][~st["is_first"]] for st in _streams(replay)]
        if method == "dense":  # the teacher: stream 0 is the driver's, prefill included; the others the agent's
            assert len(calls) == len(acts[0]) == 80 and (acts[0] == 3).all()
            assert all((a != 3).any() for a in acts[1:])
        else:  # a student never sees a scripted driver
            assert not calls and all((a != 3).any() for a in acts)
    with pytest.raises(rpwd.RpwdError, match="train.scripted_envs"):
        rpwd.load_config("smoke", "lane", "dense", {"train": {"envs": 2, "scripted_envs": 2}})


def test_actor_lr_schedule_is_linear_in_env_steps_and_reaches_the_optimiser(tmp_path):
    tr = rpwd.TrainConfig(env_steps=1100, prefill=100, ac_lr=3e-4)
    assert rpwd.actor_lr(tr, 0) == rpwd.actor_lr(tr, 5000) == 3e-4  # ac_lr_end 0: constant, the paper's
    tr.ac_lr_end = 3e-5
    assert rpwd.actor_lr(tr, 50) == rpwd.actor_lr(tr, 100) == 3e-4  # flat through prefill
    assert rpwd.actor_lr(tr, 600) == pytest.approx(1.65e-4) and rpwd.actor_lr(tr, 1100) == pytest.approx(3e-5)
    assert rpwd.actor_lr(tr, 9999) == pytest.approx(3e-5)
    # ratio 32 at B4 x T8: an update at every env step, so the optimiser's last lr is the schedule's at the last one
    cfg = smoke_cfg(tmp_path, train__env_steps=600, train__prefill=150, train__ac_lr=1e-3, train__ac_lr_end=1e-4,
                    train__eval_every=10_000, train__log_every=150, train__train_ratio=32)
    rd = rpwd.train(cfg)
    lrs = [r["ac/lr"] for r in rpwd.metrics_rows(rd, "ac/lr")]
    assert len(lrs) == 3 and lrs[0] > lrs[1] > lrs[2] > 1e-4, lrs  # window means of a falling rate
    ck = rpwd.load_checkpoint(rd / "checkpoint.pt")
    assert ck["opt_actor"]["param_groups"][0]["lr"] == pytest.approx(rpwd.actor_lr(cfg.train, 600))
    assert ck["opt_critic"]["param_groups"][0]["lr"] == 1e-3  # the critic keeps ac_lr


def test_keep_best_keeps_the_evaluation_with_the_most_return_and_the_run_reads_it(tmp_path):
    cfg = smoke_cfg(tmp_path, train__env_steps=600, train__eval_every=150, train__log_every=150, train__keep_best=True)
    rd = rpwd.train(cfg)
    evals = rpwd.metrics_rows(rd, "eval/return")
    assert [r["step"] for r in evals] == [150, 300, 450, 600]
    best = max(evals, key=lambda r: r["eval/return"])  # first of equals: a later one must beat it
    kept = rpwd.load_checkpoint(rd / "best.pt")
    final = rpwd.load_checkpoint(rd / "checkpoint.pt")
    assert kept["state"]["step"] == best["step"] and final["state"]["best_step"] == best["step"]
    assert final["state"]["best_return"] == pytest.approx(best["eval/return"]) and "replay" not in kept
    same = all(torch.equal(v, final["agent"][k]) for k, v in kept["agent"].items())
    assert same == (best["step"] == 600), "best.pt holds the weights of its evaluation, not the final ones"
    assert rpwd.agent_file(rd).name == "best.pt"
    assert rpwd.teacher_path(smoke_cfg(tmp_path, method="sparse_d")) == rd / "best.pt"  # a student's default
    ev = rpwd.evaluate(rd, split="train", episodes=1)
    assert (ev["agent"], ev["agent_step"], ev["env_steps"], ev["finished"]) == ("best.pt", best["step"], 600, True)
    plain = rpwd.train(smoke_cfg(tmp_path / "plain", train__env_steps=300, train__eval_every=150))
    assert not (plain / "best.pt").exists() and rpwd.agent_file(plain).name == "checkpoint.pt"


def test_resume_from_a_time_based_checkpoint(tmp_path):
    args = [sys.executable, str(ROOT / "rpwd.py"), "--stage", "teacher", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "train.env_steps=800", "train.ckpt_every=1000000", "train.ckpt_minutes=0.002"]
    ck = tmp_path / "lane" / "dense" / "seed0" / "checkpoint.pt"
    state = _kill_after_first_checkpoint(args, ck, 2.0)  # never an update-count checkpoint: only the clock's
    assert 0 < state["step"] < 800 and state["updates"] < 1000000 and not state["finished"]
    end = state["step"] + 40  # a resume-free budget: a few more env steps show it goes on from there
    r = subprocess.run(args + [f"train.env_steps={end}"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0 and f"at env step {state['step']}," in r.stdout, r.stderr[-2000:]
    final = torch.load(ck, map_location="cpu", weights_only=True)["state"]
    assert final["finished"] and final["step"] >= end and final["updates"] >= state["updates"]


# ----------------------------------------------------------------------------------------------------
# The released code's distillation (sparse_d_code)
# ----------------------------------------------------------------------------------------------------


def _code_setup(same: bool, **weights):
    """Teacher and sparse_d_code student on one batch, with the student's latents, the teacher's latents
    and one imagination from the student's posteriors (what code_step reads)."""
    seq, _ = _batch(smoke_cfg())
    teacher, student = _teacher_and_student("sparse_d_code", same=same)
    for k, v in weights.items():
        setattr(student.cfg.distill, k, v)
    b = student.to_tensors(seq)
    torch.manual_seed(5)
    lat = student.observe(b, prior_deter=True)
    torch.manual_seed(5)
    t_lat = teacher.observe(b, prior_deter=True)
    student.actor_critic_loss({k: v.detach() for k, v in lat.items()}, b)
    return teacher, student, b, t_lat


def test_code_distill_terms_vanish_for_the_teachers_weights():
    for same in (True, False):
        teacher, student, b, t_lat = _code_setup(same)
        if not same:
            with torch.no_grad():  # fresh reward heads are zero-initialised: give the teacher's an opinion
                teacher.wm.reward[-1].bias.normal_()
        logs = student.code_step(t_lat)
        for k in ("imag_reward", "imag_next_kl", "imag_next_deter"):
            assert (float(logs[f"distill/{k}"]) == 0.0) == same, (same, k, logs)
        assert float(logs["distill/pair"]) >= 0.0  # a metric-learning loss, not an alignment: not 0 at equal weights
    pred = torch.rand(4, 6)
    zero = rpwd.code_distill_losses(*(torch.ones(3, 2),) * 2, *(torch.zeros(3, 2, 4, 5).log_softmax(-1),) * 2,
                                    *(torch.ones(3, 2, 7),) * 2, pred, pred, torch.ones(4, 6))
    assert all(float(v) == 0.0 for v in zero.values())


def test_pair_target_is_the_released_multi_step_bisimulation_target():
    """pair_target against its formula written as loops: d_T(i, t) = sum_k gamma^k prod_{m<=k} c^i_{t+m}
    (alpha_r |r^i_{t+k} - r^j_{t+k}| + gamma |phi^i_{t+k} - phi^j_{t+k}|), j = perm(i), zero past the horizon."""
    g = torch.Generator().manual_seed(0)
    H, N, P, K, gamma, alpha = 5, 4, 3, 3, 0.9, 1.3
    r, phi = torch.randn(H, N, generator=g), torch.randn(H, N, P, generator=g)
    c = (torch.rand(H, N, generator=g) > 0.3).float()
    perm = torch.tensor([2, 0, 3, 1])
    want = torch.zeros(H, N)
    for t in range(H):
        for i in range(N):
            j, alive = int(perm[i]), 1.0
            for k in range(K):
                if t + k >= H:
                    break
                alive *= float(c[t + k, i])
                want[t, i] += gamma ** k * alive * (alpha * abs(r[t + k, i] - r[t + k, j])
                                                    + gamma * (phi[t + k, i] - phi[t + k, j]).norm())
    assert torch.allclose(rpwd.pair_target(r, c, phi, perm, K, gamma, alpha), want, atol=1e-5)


def test_code_distill_no_gradient_reaches_the_teacher_or_the_actor():
    teacher, student, b, t_lat = _code_setup(False)
    with torch.no_grad():  # a teacher reward head that predicts something, so the reward term has a gradient
        teacher.wm.reward[-1].bias.normal_()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    actor = {k: v.clone() for k, v in student.actor.state_dict().items()}
    phi = [p.clone() for p in student.pair_phi.parameters()]
    reward = [p.clone() for p in student.wm.reward.parameters()]
    student.code_step(t_lat)
    assert all(p.grad is None for p in teacher.parameters())
    assert all(torch.equal(before[k], v) for k, v in teacher.state_dict().items())
    assert all(p.grad is None for p in student.actor.parameters())
    assert all(torch.equal(actor[k], v) for k, v in student.actor.state_dict().items())
    assert any(not torch.equal(a, p) for a, p in zip(phi, student.pair_phi.parameters()))  # phi head learns
    assert any(not torch.equal(a, p) for a, p in zip(reward, student.wm.reward.parameters()))  # so does the reward head


def test_code_distill_with_zero_weights_is_sparse_d():
    seq, _ = _batch(smoke_cfg())
    out = {}
    for method in ("sparse_d", "sparse_d_code"):
        teacher, student = _teacher_and_student(method, same=False)
        for k in ("imag_reward", "imag_next_kl", "imag_next_deter", "pair"):
            setattr(student.cfg.distill, k, 0.0)
        torch.manual_seed(3)
        logs, _ = student.update(seq)
        out[method] = (logs, {k: v.clone() for k, v in student.wm.state_dict().items()})
    assert out["sparse_d"][0] == out["sparse_d_code"][0]  # the same world-model (and every other) loss
    assert all(torch.equal(v, out["sparse_d_code"][1][k]) for k, v in out["sparse_d"][1].items())


def test_code_distill_reward_term_pulls_the_reward_head_to_the_teachers():
    teacher, student, b, t_lat = _code_setup(False, imag_next_kl=0.0, imag_next_deter=0.0, pair=0.0)
    with torch.no_grad():  # a teacher whose reward head predicts a large dense reward everywhere
        teacher.wm.reward[-1].bias.copy_(torch.log(student.twohot.encode(torch.tensor(50.0)) + 1e-9))
    student.opt_wm = torch.optim.Adam(student.opt_wm.param_groups[0]["params"], lr=3e-3)
    first = float(student.code_step(t_lat)["distill/imag_reward"])
    for _ in range(30):
        last = float(student.code_step(t_lat)["distill/imag_reward"])
    assert last < 0.2 * first


def test_sparse_d_code_is_a_matrix_method_and_trains_on_smoke(smoke_teacher, smoke_overtake_teacher):
    assert "sparse_d_code" in rpwd.METHODS and "sparse_d_code" in rpwd.MATRIX_METHODS
    r = cli("--stage", "student", "--method", "sparse_d_code", "--preset", "smoke", "--out", str(smoke_teacher))
    assert r.returncode == 0, r.stderr[-2000:]  # trains, or says it already has (the parametrised test above)
    rd = smoke_teacher / "lane" / "sparse_d_code" / "seed0"
    rows = rpwd.metrics_rows(rd)
    logged = set().union(*rows)
    assert {"distill/imag_reward", "distill/imag_next_kl", "distill/imag_next_deter", "distill/pair",
            "distill/post_deter"} <= logged
    r = cli("--stage", "student", "--method", "sparse_d_code", "--task", "overtake", "--preset", "smoke",
            "--out", str(smoke_overtake_teacher))
    assert r.returncode == 0, r.stderr[-2000:]


def test_her_free_successes_and_the_minimum_goal_distance():
    """A car that stands still for a while: every relabelled goal of the paper's HER lies within the success
    radius there (free); min_goal_dist draws goals at least that far from the start step, and a copy whose window
    holds none is masked out whole instead of being given a near goal."""
    T = 20
    x = np.concatenate([np.zeros(10), np.arange(1, 11) * 1.5])  # 10 steps still, then 1.5 m a step
    seq = {"achieved_goal": np.stack([x, np.zeros(T)], -1), "desired_goal": np.tile([[99.0, 0.0]], (T, 1)),
           "reward": np.zeros(T, np.float32), "is_terminal": np.zeros(T, np.float32), "is_first": np.eye(1, T, dtype=bool)[0],
           "mask": np.ones(T, np.float32), "heading": np.zeros(T, np.float32)}
    copies = rpwd.her_relabel(seq, k=200, horizon=5, rng=np.random.default_rng(0))[1:]
    still = [c["her_free"] for c in copies if np.flatnonzero(c["reward"])[0] < 9]
    assert still and all(still)
    far = rpwd.her_relabel(seq, k=200, horizon=5, rng=np.random.default_rng(0), min_goal_dist=3.0)[1:]
    used = [c for c in far if c["her_used"]]
    masked = [c for c in far if not c["her_used"]]
    assert used and masked  # t0 in the still part, 5 steps short of the drive: nothing 3 m away in the window
    for c in used:
        assert np.linalg.norm(c["desired_goal"][0] - seq["achieved_goal"][c["her_t0"]]) >= 3.0
        assert not c["her_free"] and c["mask"].sum() > 0
    for c in masked:
        assert c["mask"].sum() == 0 and not c["her_free"]
    assert not any(c["her_free"] for c in far) and np.mean([c["her_free"] for c in copies]) > 0.5


def test_her_steps_after_the_relabelled_success_and_what_a_batch_shows():
    """A car that crashes at the end of its episode, the next one starting in the same sequence. The kit's HER
    ends every copy at its relabelled success, so no copy shows the crash; her.mask_after_success False (the
    released code) keeps the episode's later steps, the crash's terminal and penalty with them, and still masks
    the other episode. batch_events counts what the losses see."""
    seq = _line_seq(T=16, spacing=1.0, firsts=(0, 12))
    seq["flags"] = np.zeros((16, 2), np.float32)
    seq["flags"][11, 0] = seq["is_terminal"][11] = 1  # the crash ends the first episode
    seq["reward"][11] = -150.0
    kw = dict(k=40, horizon=5, success_reward=200.0, collision_penalty=150.0)
    cut = rpwd.her_relabel(seq, rng=np.random.default_rng(0), **kw)[1:]
    kept = rpwd.her_relabel(seq, rng=np.random.default_rng(0), mask_after_success=False, **kw)[1:]
    first = [i for i, c in enumerate(cut) if c["her_t0"] < 11]  # copies of the crashing episode
    assert first and len(first) < len(cut)
    for i, (c, d) in enumerate(zip(cut, kept)):
        t_s = int(np.flatnonzero(c["is_terminal"])[0])
        assert np.array_equal(c["desired_goal"], d["desired_goal"]) and d["is_terminal"][t_s] == 1  # same draws
        episode = np.arange(16) < 12 if c["her_t0"] < 12 else np.arange(16) >= 12
        assert np.array_equal(d["mask"] > 0, episode)  # the whole episode, never the other one
        assert np.all(c["mask"][t_s + 1:] == 0) and c["reward"][t_s] == d["reward"][t_s]
        if i in first and t_s < 11:
            assert d["is_terminal"][11] == 1 and d["reward"][11] == -150.0 and c["mask"][11] == 0
            assert d["reward"][t_s + 1:11].sum() == 0  # no second success after the first
    stack = lambda rows: {k: np.stack([r[k] for r in rows]) for k in ("mask", "flags", "is_terminal", "reward")}
    ev_cut, ev_kept, ev_plain = (rpwd.batch_events(stack(r)) for r in (cut, kept, [seq]))
    assert ev_plain == {"batch/steps": 16.0, "batch/crashes_per_1k": 1e3 / 16, "batch/successes_per_1k": 0.0}
    assert ev_cut["batch/crashes_per_1k"] < ev_kept["batch/crashes_per_1k"] and ev_kept["batch/crashes_per_1k"] > 0
    assert ev_cut["batch/successes_per_1k"] > ev_kept["batch/successes_per_1k"] > 0
    assert ev_cut["batch/steps"] < ev_kept["batch/steps"]


def test_matrix_job_failure_is_one_line_and_stops_the_matrix(tmp_path, monkeypatch):
    monkeypatch.setattr(rpwd, "MATRIX_METHODS", ("sparse",))
    monkeypatch.setattr(rpwd, "ABLATIONS", ())
    rd = tmp_path / "runs" / "lane" / "dense" / "seed0"
    rd.mkdir(parents=True)
    (rd / "checkpoint.pt").write_bytes(b"not a checkpoint")  # the teacher's cell cannot resume
    with pytest.raises(rpwd.RpwdError, match=r"matrix cell lane/dense/0 failed \(rpwd: error: corrupt checkpoint"):
        rpwd.matrix("smoke", seeds=[0], tasks=["lane"], out=str(tmp_path / "runs"), results=str(tmp_path / "res"),
                    jobs=2)
    assert "Traceback" not in (rd / "log.txt").read_text()
    log = [json.loads(l) for l in (tmp_path / "runs" / "matrix_log.jsonl").read_text().splitlines()]
    assert [(r["method"], r["rc"]) for r in log] == [("dense", 2)]  # the CLI's code; its student never started
