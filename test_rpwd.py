"""rpwd tests, in three tiers: unit tests of pure pieces, env contract tests, end-to-end CLI smoke runs.

Run: python -m pytest -q test_rpwd.py
"""
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rpwd

ROOT = Path(__file__).resolve().parent
CFG = rpwd.EnvConfig()


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "rpwd.py"), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def step_state(**kw):
    """A neutral step of privileged quantities: on the centre line at cruise speed, nothing happening."""
    st = dict(lateral_offset=0.0, heading_error=0.0, speed=CFG.cruise_kmh / 3.6, v_par=CFG.cruise_kmh / 3.6,
              v_perp=0.0, ds=0.5, collision=False, lane_invasion=False, stalled_s=0.0, success=False,
              spawn_offset=0.0, lead_gap=30.0, exceed_once=False, exceed_new=False, overtaken_new=False)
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
    assert f(ds=1.0)["progress"] > 0
    assert f(collision=True)["collision"] == -500.0  # paper value; the authors' code used 50
    assert f(exceed_new=True)["exceed"] == 200.0 and f(overtaken_new=True)["overtake"] == 200.0
    assert f()["exceed"] == f()["overtake"] == 0
    assert f(lead_gap=30.0)["lane_discipline"] > 0  # far from the lead: keep the lane
    assert f(lead_gap=30.0, spawn_offset=4.0)["lane_discipline"] < 0  # early lane change
    assert f(lead_gap=3.0, spawn_offset=4.0)["lane_discipline"] == 0  # beside the lead: free
    assert f(lead_gap=-20.0, spawn_offset=4.0, exceed_once=True)["lane_discipline"] < 0  # come back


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


@pytest.mark.parametrize("task", rpwd.TASKS)
def test_bev_is_semantic_and_egocentric(task):
    env = rpwd.make_env(task, "train")
    obs, _ = env.reset(seed=0)
    pix = obs["bev"].reshape(3, -1).T
    palette = {tuple(c) for c in rpwd.PALETTE}
    assert {tuple(p) for p in pix} <= palette  # no anti-aliasing: every pixel is one class
    present = {tuple(p) for p in pix}
    assert {(128, 64, 128), (157, 234, 50), (0, 0, 142), (0, 0, 0)} <= present
    # the ego sits at the bottom-centre quarter and faces up: more road ahead than behind
    cls = (obs["bev"] == np.array([0, 0, 142])[:, None, None]).all(0)
    rows = np.flatnonzero(cls[:, 30:34].any(1))
    assert rows.min() > 40 and rows.max() < 56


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
    assert all(r["length_m"] > 100 for r in rows)


# ----------------------------------------------------------------------------------------------------
# Tier 3: CLI
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("args,needle", [
    (["--stage", "render", "--task", "highway"], "lane"),
    (["--stage", "render", "--split", "val"], "train"),
    (["--stage", "render", "--set", "env.bev_sise=32"], "bev_size"),
    (["--stage", "render", "--preset", "huge"], "smoke"),
    (["--stage", "dance"], "render"),
])
def test_cli_bad_input_is_one_line(args, needle):
    r = cli(*args)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr


def test_cli_render_and_bench(tmp_path):
    r = cli("--stage", "render", "--task", "overtake", "--split", "test", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    import cv2
    img = cv2.imread(str(tmp_path / "render" / "overtake_test.png"))
    assert img is not None and img.shape[0] == 128 and img.shape[1] > 8 * 128
    out = rpwd.bench_env(steps=50, repeats=1)
    assert set(out["speedup_vs_racetrack"]) == {"lane", "overtake"}
    assert all(v > 0 for v in out["steps_per_s"].values())
