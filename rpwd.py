"""rpwd: reward-privileged world-model distillation, in one file.

A DreamerV3-style *teacher* learns a world model from a dense, privileged driving reward. A *student*
trained only on the sparse task reward has its world model pulled toward the frozen teacher's latent
dynamics; its policy never imitates the teacher. The paper ran CARLA; rpwd runs the same experiment on
highway-env roads with a semantic bird's-eye view (BEV) rendered by OpenCV, on a laptop CPU.

Copy-paste commands (from the repository root):

    pip install -r requirements.txt
    python -m pytest -q test_rpwd.py
    python rpwd.py --stage render --task lane --split train     # a PNG strip of BEV frames
    python rpwd.py --stage bench                                # env steps/s vs highway-env racetrack-v0
    python rpwd.py --stage teacher                              # dense-reward teacher (cpu preset)

Glossary
    BEV      ego-centred, heading-up top-down semantic image, uint8 (3, H, W), Cityscapes palette.
    route    one drivable road with a spawn point and a goal; a task's split is a list of routes.
    s, d     route coordinates: s metres along the spawn lane, d metres left of its centre.
    goal     the desired goal (route end) as the ego sees it: (forward, left) metres in the ego frame.
    achieved_goal / desired_goal   ego and goal positions in world metres; HER relabels with them.
    dense    the teacher's privileged shaped reward; sparse: 1 on the terminal step of a success.
    HER      hindsight experience replay: copies of a sequence whose goal is a state reached later.
    deter    the RSSM's deterministic (GRU) state h_t.
    stoch    the RSSM's categorical stochastic state z_t (S variables of K classes).
    post     the posterior q(z_t | h_t, o_t), which sees the observation.
    prior    the prior p(z_t | h_t), the dynamics' prediction without the observation.

Sections, in run order: config -> env (roads, BEV renderer, rewards, HER) -> bench/render -> main().
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import yaml
from gymnasium import spaces
from highway_env import utils as hw_utils
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

ROOT = Path(__file__).resolve().parent
TASKS = ("lane", "overtake")
SPLITS = ("train", "test")
REWARDS = ("dense", "sparse")


class RpwdError(ValueError):
    """Bad input: the CLI prints it as one line and exits non-zero."""


def check_choice(name: str, value: Any, choices) -> None:
    if value not in choices:
        raise RpwdError(f"unknown {name} {value!r}; choose one of: {', '.join(map(str, choices))}")


# =====================================================================================================
# Config: typed dataclasses are the source of truth; configs.yaml holds named blocks merged in order
# (defaults -> preset -> task -> method), then --set key=value overrides.
# =====================================================================================================


@dataclass
class EnvConfig:
    # Observation
    bev_size: int = 64  # H = W of the BEV (128 in the paper preset)
    bev_metres: float = 40.0  # side of the square view: a 20 m high camera with a 90 deg lens in CARLA
    bev_behind: float = 0.25  # fraction of the view behind the ego, so it sees more road ahead
    marking_width: float = 0.3  # painted line width (m); at least one pixel
    # Simulation
    control_hz: float = 10.0
    substeps: int = 2  # bicycle-model integration steps per control step
    max_steps: int = 1000  # T: truncation, not termination
    lane_width: float = 4.0
    steer_gain: float = 1.0  # wheel angle (rad) per unit of steer command
    cruise_kmh: float = 20.0  # throttle 0.3 settles here (highway-env has no drag, so we add some)
    drag: float = 0.5  # 1/s: linear drag; throttle 0 coasts down with this time constant
    rolling: float = 0.2  # m/s^2: rolling resistance, so coasting actually stops
    spawn_jitter: float = 0.3  # m lateral and 0.05 * this rad heading noise at spawn (seeded)
    stall_kmh: float = 1.0
    stall_seconds: float = 10.0
    success_radius: float = 2.0
    # Sparse reward (paper: 1 and 0; authors' code: 200 and -150 for lane following)
    success_reward: float = 1.0
    collision_penalty: float = 0.0
    # Lane dense reward (authors' constants; the paper gives the terms and +200)
    lane_centre: float = 40.0  # -c * min(|d|, 2)^2
    lane_heading: float = 100.0  # -c * min(|psi| / pi, 0.5)^2
    lane_speed: float = 1.0  # c * (1 - |v_par - v*| / v*) - c * |v_perp|
    lane_invasion: float = 20.0  # per event
    lane_collision: float = 500.0  # per event
    lane_progress: float = 60.0  # per metre of route progress
    lane_goal: float = 200.0
    low_speed: float = 2.0  # per step below stall_kmh
    stall_penalty: float = 50.0  # per step once stalled longer than stall_seconds
    # Overtake dense reward
    ot_speed_target: float = 5.0  # m/s
    ot_speed_scale: float = 0.5  # (v* - |v_par - v*| - 2 |v_perp|) * scale
    ot_progress: float = 2.0  # per metre along the route
    ot_collision: float = 500.0  # paper; the authors' code used 50
    ot_stay: float = 0.3  # +-c / (0.5 + |dy|) lane-discipline shaping
    ot_early_dist: float = 10.0  # lane changes with the lead further ahead than this are early
    ot_exceed: float = 200.0
    ot_overtake: float = 200.0
    ot_overtake_ahead: float = 8.0  # m ahead of the lead ...
    ot_overtake_centre: float = 0.68  # ... and this close to the spawn lane centre
    ot_band_right: float = 2.0  # leaving [-right, lane_width + left] around the spawn lane ends it
    ot_band_left: float = 2.0
    # Lead vehicle (authors' code: steer 0.04 flipping at +-0.2 m, triggered within 20 m)
    lead_swing_steer: float = 0.04  # rad of heading offset while swinging
    lead_swing_amplitude: float = 0.2
    lead_swing_trigger: float = 20.0


@dataclass
class Config:
    task: str = "lane"
    method: str = "dense"
    preset: str = "cpu"
    seed: int = 0
    device: str = "cpu"
    out: str = "runs"
    env: EnvConfig = field(default_factory=EnvConfig)


def _field_types(cls) -> dict[str, Any]:
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    return {k: eval(v, globals()) if isinstance(v, str) else v for k, v in hints.items()}


def _coerce(key: str, value: Any, typ: Any) -> Any:
    """Check one value against its dataclass type; ints are accepted where floats are asked for."""
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ in (int, float, str, bool):
        if isinstance(value, typ) and not (typ is int and isinstance(value, bool)):
            return value
        raise RpwdError(f"config key {key!r} wants {typ.__name__}, got {value!r}")
    return value


def build_dataclass(cls, data: dict, prefix: str = ""):
    """Make cls from a nested dict, refusing unknown keys and wrong types with one line."""
    types = _field_types(cls)
    if not isinstance(data, dict):
        raise RpwdError(f"config block {prefix.rstrip('.') or '<root>'} must be a mapping, got {data!r}")
    kwargs = {}
    for key, value in data.items():
        if key not in types:
            raise RpwdError(f"unknown config key {prefix + key!r}; valid keys: {', '.join(types)}")
        typ = types[key]
        if dataclasses.is_dataclass(typ):
            kwargs[key] = build_dataclass(typ, value, prefix + key + ".")
        else:
            kwargs[key] = _coerce(prefix + key, value, typ)
    return cls(**kwargs)


def merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in (update or {}).items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_blocks(path: Path = ROOT / "configs.yaml") -> dict:
    with open(path) as f:
        return yaml.safe_load(f) or {}


def parse_sets(pairs: list[str] | None) -> dict:
    """['env.bev_size=128', 'seed=1'] -> nested dict, values parsed as YAML scalars."""
    out: dict = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise RpwdError(f"--set wants key=value, got {pair!r}")
        key, raw = pair.split("=", 1)
        node = out
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = yaml.safe_load(raw)
    return out


def load_config(preset: str = "cpu", task: str = "lane", method: str = "dense",
                overrides: dict | list | None = None) -> Config:
    """Merge configs.yaml blocks defaults -> preset -> task -> method, then overrides."""
    blocks = read_blocks()
    check_choice("preset", preset, blocks.get("presets", {}))
    check_choice("task", task, TASKS)
    check_choice("method", method, blocks.get("methods", {}))
    data = merge(blocks.get("defaults", {}), blocks["presets"][preset] or {})
    data = merge(data, (blocks.get("tasks") or {}).get(task) or {})
    data = merge(data, blocks["methods"][method] or {})
    data = merge(data, {"preset": preset, "task": task, "method": method})
    data = merge(data, parse_sets(overrides) if isinstance(overrides, list) else (overrides or {}))
    return build_dataclass(Config, data)


# =====================================================================================================
# Env, part 1: roads. Each route is a chain of highway-env lanes (StraightLane / CircularLane) built
# from pieces (length, signed radius); one lane for the lane task, two (spawn + passing, to the left)
# for overtake. The ego's segment is tracked along the chain, so a step never searches all lanes.
# =====================================================================================================


@dataclass
class Route:
    name: str
    kind: str  # "reference" | "multi-turn" | "single-turn" | "straight" | "two-lane"
    lanes: list  # per segment: [spawn lane, passing lane, ...]
    seg_start: np.ndarray  # s at the start of each segment (metres along the spawn lane)
    s_spawn: float
    s_goal: float
    lead: dict | None = None  # overtake: {"gap": m ahead of the ego, "speed": m/s}
    network: RoadNetwork | None = None

    @property
    def length(self) -> float:
        return self.s_goal - self.s_spawn

    def locate(self, pos: np.ndarray, seg: int) -> tuple[int, float, float]:
        """World position -> (segment, s, d) on the spawn lane, starting from a known segment."""
        for _ in range(len(self.lanes)):
            lane = self.lanes[seg][0]
            s_loc, d = lane.local_coordinates(pos)
            if s_loc > lane.length and seg + 1 < len(self.lanes):
                seg += 1
            elif s_loc < 0 and seg > 0:
                seg -= 1
            else:
                break
        return seg, float(self.seg_start[seg] + s_loc), float(d)

    def pose(self, s: float, d: float = 0.0) -> tuple[np.ndarray, float, int]:
        """Route coordinates -> (world position, lane heading, segment)."""
        seg = int(np.clip(np.searchsorted(self.seg_start, s, side="right") - 1, 0, len(self.lanes) - 1))
        lane = self.lanes[seg][0]
        s_loc = s - self.seg_start[seg]
        return lane.position(s_loc, d), float(lane.heading_at(s_loc)), seg

    def heading_at(self, seg: int, s: float) -> float:
        return float(self.lanes[seg][0].heading_at(s - self.seg_start[seg]))

    def curvature_stats(self) -> dict:
        """Turn count, total turning (deg) and tightest radius between spawn and goal."""
        radii, turning, s0 = [], 0.0, 0.0
        for seg, lanes in enumerate(self.lanes):
            lane = lanes[0]
            lo, hi = max(self.seg_start[seg], self.s_spawn), min(self.seg_start[seg] + lane.length, self.s_goal)
            if isinstance(lane, CircularLane) and hi > lo:
                radii.append(lane.radius)
                turning += math.degrees((hi - lo) / lane.radius)
        return {"turns": len(radii), "turning_deg": round(turning, 1),
                "min_radius_m": round(min(radii), 1) if radii else None}


def build_route(name, kind, pieces, n_lanes, width, s_spawn, s_goal, lead=None) -> Route:
    """pieces: [(length m, signed radius m; 0 = straight, > 0 turns left)] from the origin facing +x."""
    pos, heading = np.zeros(2), 0.0
    lanes, starts, s = [], [], 0.0
    net = RoadNetwork()
    for i, (length, radius) in enumerate(pieces):
        left = np.array([-math.sin(heading), math.cos(heading)])
        fwd = np.array([math.cos(heading), math.sin(heading)])
        seg = []
        for k in range(n_lanes):
            if radius == 0:
                lane = StraightLane(pos + k * width * left, pos + length * fwd + k * width * left, width=width)
            elif radius > 0:  # left turn: centre on the left, passing lanes are inner
                c = pos + radius * left
                phase = heading - math.pi / 2
                lane = CircularLane(c, radius - k * width, phase, phase + length / radius, clockwise=True, width=width)
            else:
                r = -radius
                c = pos - r * left
                phase = heading + math.pi / 2
                lane = CircularLane(c, r + k * width, phase, phase - length / r, clockwise=False, width=width)
            net.add_lane(f"n{i}", f"n{i + 1}", lane)
            seg.append(lane)
        lanes.append(seg)
        starts.append(s)
        pos = seg[0].position(seg[0].length, 0.0)
        heading = float(seg[0].heading_at(seg[0].length))
        s += length
    return Route(name, kind, lanes, np.array(starts), float(s_spawn), float(s_goal), lead, net)


def _winding_pieces(rng, total, straight=(15, 50), radius=(40, 120), angle=(20, 80)) -> list:
    """Alternate straights and arcs; steer back toward +x so a long road never crosses itself."""
    pieces, heading, s = [], 0.0, 0.0
    while s < total:
        length = rng.uniform(*straight)
        pieces.append((length, 0.0))
        r, a = rng.uniform(*radius), math.radians(rng.uniform(*angle))
        sign = -np.sign(heading) if abs(heading) > math.radians(40) else rng.choice([-1.0, 1.0])
        pieces.append((r * a, float(sign * r)))
        heading += sign * a
        s += length + r * a
    return pieces


def _cut(pieces, s0, s1) -> list:
    """The part of a piece list between s0 and s1 (arcs cut keep their radius)."""
    out, s = [], 0.0
    for length, radius in pieces:
        lo, hi = max(s, s0), min(s + length, s1)
        if hi > lo:
            out.append((hi - lo, radius))
        s += length
    return out


LANE_ROUTE_M = 150.0  # driven length of every lane route
LEAD_IN, RUN_OUT = 10.0, 40.0  # road drawn before the spawn and after the goal


def lane_routes(split: str, width: float) -> list[Route]:
    """train: 10 non-overlapping sub-routes of one long winding reference road (seed 7).
    test: separately generated roads (seed 11) of three kinds, two each: multi-turn, single-turn, straight."""
    if split == "train":
        ref = _winding_pieces(np.random.default_rng(7), 10 * LANE_ROUTE_M + 2 * RUN_OUT)
        routes = []
        for i in range(10):
            s0 = LEAD_IN + i * LANE_ROUTE_M
            piece = _cut(ref, s0 - LEAD_IN, s0 + LANE_ROUTE_M + RUN_OUT)
            routes.append(build_route(f"lane-train-{i}", "reference", piece, 1, width, LEAD_IN, LEAD_IN + LANE_ROUTE_M))
        return routes
    rng = np.random.default_rng(11)
    total = LEAD_IN + LANE_ROUTE_M + RUN_OUT
    routes = []
    for i in range(2):
        multi = _winding_pieces(rng, total, straight=(8, 25), radius=(30, 70), angle=(30, 80))
        routes.append(build_route(f"lane-test-multi-{i}", "multi-turn", _cut(multi, 0, total), 1, width, LEAD_IN, LEAD_IN + LANE_ROUTE_M))
    for i in range(2):
        r, a = rng.uniform(35, 60), math.radians(rng.uniform(70, 110))
        sign = 1.0 if i == 0 else -1.0
        arc = r * a
        pre = rng.uniform(30, 50)
        pieces = [(pre + LEAD_IN, 0.0), (arc, sign * r), (total - pre - LEAD_IN - arc, 0.0)]
        routes.append(build_route(f"lane-test-single-{i}", "single-turn", pieces, 1, width, LEAD_IN, LEAD_IN + LANE_ROUTE_M))
    for i in range(2):
        routes.append(build_route(f"lane-test-straight-{i}", "straight", [(total, 0.0)], 1, width, LEAD_IN, LEAD_IN + LANE_ROUTE_M))
    return routes


OT_ROUTE_M = 140.0


def overtake_routes(split: str, width: float) -> list[Route]:
    """Two-lane roads, ego in the right lane behind one scripted lead.
    train: 6 straight roads, lead 40-45 m ahead at 1.8-2.2 m/s (seed 5).
    test: 4 gently curved roads (radius 120-250 m), lead 32-38 m ahead at 2.3-2.7 m/s (seed 13)."""
    total = LEAD_IN + OT_ROUTE_M + RUN_OUT
    if split == "train":
        rng = np.random.default_rng(5)
        return [build_route(f"overtake-train-{i}", "two-lane", [(total, 0.0)], 2, width, LEAD_IN, LEAD_IN + OT_ROUTE_M,
                            {"gap": float(rng.uniform(40, 45)), "speed": float(rng.uniform(1.8, 2.2))})
                for i in range(6)]
    rng = np.random.default_rng(13)
    routes = []
    for i in range(4):
        r = rng.uniform(120, 250) * (1 if i % 2 == 0 else -1)
        pre = rng.uniform(20, 40)
        arc = min(0.6 * abs(r), total - pre - 10)
        pieces = [(pre, 0.0), (arc, float(r)), (total - pre - arc, 0.0)]
        routes.append(build_route(f"overtake-test-{i}", "two-lane", pieces, 2, width, LEAD_IN, LEAD_IN + OT_ROUTE_M,
                                  {"gap": float(rng.uniform(32, 38)), "speed": float(rng.uniform(2.3, 2.7))}))
    return routes


def make_routes(task: str, split: str, width: float = 4.0) -> list[Route]:
    check_choice("task", task, TASKS)
    check_choice("split", split, SPLITS)
    return (lane_routes if task == "lane" else overtake_routes)(split, width)


def route_table() -> list[dict]:
    """What the README documents: count, length and curvature of every route of every split."""
    rows = []
    for task in TASKS:
        for split in SPLITS:
            for r in make_routes(task, split):
                rows.append({"task": task, "split": split, "route": r.name, "kind": r.kind,
                             "length_m": round(r.length, 1), **r.curvature_stats(),
                             **({"lead_gap_m": round(r.lead["gap"], 1), "lead_speed_ms": round(r.lead["speed"], 2)}
                                if r.lead else {})})
    return rows


# =====================================================================================================
# Env, part 2: the BEV renderer. Each route is rasterised once into a class-index map (0 background,
# 1 road, 2 marking, 3 vehicle); a step warps the ego's view out of it (nearest neighbour, so every
# pixel stays one class), draws the vehicles, then maps classes to the Cityscapes palette.
# =====================================================================================================

PALETTE = np.array([(0, 0, 0), (128, 64, 128), (157, 234, 50), (0, 0, 142)], dtype=np.uint8)
BACKGROUND, ROAD, MARKING, VEHICLE = range(4)


class Raster:
    def __init__(self, route: Route, mpp: float, marking_width: float, width: float):
        self.mpp = mpp
        edge_pts, dash_pts, road_quads = [], [], []
        n_lanes = len(route.lanes[0])
        for seg in route.lanes:
            for k, lane in enumerate(seg):
                ss = np.append(np.arange(0.0, lane.length, 1.0), lane.length)
                left = np.array([lane.position(s, width / 2) for s in ss])
                right = np.array([lane.position(s, -width / 2) for s in ss])
                road_quads += [np.array([right[j], right[j + 1], left[j + 1], left[j]]) for j in range(len(ss) - 1)]
                if k == 0:
                    edge_pts.append(right)
                if k == n_lanes - 1:
                    edge_pts.append(left)
                else:  # dashed line between lanes: 3 m paint, 3 m gap
                    dash_pts += [left[j:j + 4] for j in range(0, len(ss) - 3, 6)]
        pts = np.concatenate(edge_pts)
        self.x0, self.y1 = pts[:, 0].min() - 10, pts[:, 1].max() + 10
        w = int(math.ceil((pts[:, 0].max() + 10 - self.x0) / mpp))
        h = int(math.ceil((self.y1 - pts[:, 1].min() + 10) / mpp))
        self.grid = np.zeros((h, w), np.uint8)
        px = lambda a: np.round(self.to_px(a)).astype(np.int32)
        cv2.fillPoly(self.grid, [px(q) for q in road_quads], ROAD, lineType=cv2.LINE_8)
        thick = max(1, int(round(marking_width / mpp)))
        cv2.polylines(self.grid, [px(p) for p in edge_pts + dash_pts], False, MARKING, thick, lineType=cv2.LINE_8)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World metres (y up) -> raster (col, row)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x0) / self.mpp, (self.y1 - xy[..., 1]) / self.mpp], -1)

    def view(self, pos: np.ndarray, heading: float, size: int, behind: float) -> tuple[np.ndarray, tuple]:
        """Class map (size, size) of the ego's view: heading up, ego at row (1 - behind) * size."""
        ve, ue = (1 - behind) * size, size / 2
        sh, ch = math.sin(heading), math.cos(heading)
        col0, row0 = self.to_px(pos)
        # dst (u, v) -> src: col = c + u sin h - v cos h, row = r + u cos h + v sin h
        m = np.array([[sh, -ch, col0 + ve * ch - ue * sh], [ch, sh, row0 - ve * sh - ue * ch]])
        out = cv2.warpAffine(self.grid, m, (size, size), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
        return out, (pos, sh, ch, ve, ue)

    def draw_box(self, cls_map, frame, centre, heading, length, width) -> None:
        pos, sh, ch, ve, ue = frame
        c, s = math.cos(heading), math.sin(heading)
        corners = centre + np.array([[l * c - w * s, l * s + w * c] for l, w in
                                     [(length / 2, width / 2), (length / 2, -width / 2),
                                      (-length / 2, -width / 2), (-length / 2, width / 2)]])
        rel = corners - pos
        f = rel[:, 0] * ch + rel[:, 1] * sh  # metres ahead of the ego
        l = -rel[:, 0] * sh + rel[:, 1] * ch  # metres left of the ego
        uv = np.stack([ue - l / self.mpp, ve - f / self.mpp], -1)
        cv2.fillConvexPoly(cls_map, np.round(uv).astype(np.int32), VEHICLE, lineType=cv2.LINE_8)


def colorize(cls_map: np.ndarray) -> np.ndarray:
    """Class map (H, W) -> channels-first RGB (3, H, W) uint8."""
    return np.ascontiguousarray(PALETTE[cls_map].transpose(2, 0, 1))


# =====================================================================================================
# Env, part 3: rewards (pure functions of one step's privileged quantities) and the goal the ego sees.
# =====================================================================================================


def goal_obs(desired: np.ndarray, achieved: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Desired goal in the ego frame: (metres ahead, metres left). Works on (2,) or (T, 2) arrays."""
    delta = np.asarray(desired, np.float64) - np.asarray(achieved, np.float64)
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([delta[..., 0] * c + delta[..., 1] * s, -delta[..., 0] * s + delta[..., 1] * c], -1).astype(np.float32)


def low_speed_terms(speed: float, stalled_s: float, cfg: EnvConfig) -> dict:
    slow = speed < cfg.stall_kmh / 3.6
    return {"low_speed": -cfg.low_speed * slow,
            "stall": -cfg.stall_penalty * (slow and stalled_s > cfg.stall_seconds)}


def lane_dense_terms(st: dict, cfg: EnvConfig) -> dict:
    """Paper: centre and heading penalties, speed toward 20 km/h, low-speed, events, progress, goal."""
    v_star = cfg.cruise_kmh / 3.6
    return {
        "centre": -cfg.lane_centre * min(abs(st["lateral_offset"]), 2.0) ** 2,
        "heading": -cfg.lane_heading * min(abs(st["heading_error"]) / math.pi, 0.5) ** 2,
        "speed": cfg.lane_speed * (1 - abs(st["v_par"] - v_star) / v_star) - cfg.lane_speed * abs(st["v_perp"]),
        **low_speed_terms(st["speed"], st["stalled_s"], cfg),
        "invasion": -cfg.lane_invasion * st["lane_invasion"],
        "collision": -cfg.lane_collision * st["collision"],
        "progress": cfg.lane_progress * st["ds"],
        "goal": cfg.lane_goal * st["success"],
    }


def overtake_dense_terms(st: dict, cfg: EnvConfig) -> dict:
    """Paper: progress and speed along the lane, low-speed, collision, lane discipline, exceed/overtake."""
    v = cfg.ot_speed_target
    dy = abs(st["spawn_offset"])
    in_lane = dy < cfg.lane_width / 2
    if st["exceed_once"] or st["lead_gap"] > cfg.ot_early_dist:  # before the pass and after it: keep the lane
        stay = cfg.ot_stay / (0.5 + dy) if in_lane else -cfg.ot_stay
    else:  # beside the lead: free to change lanes
        stay = 0.0
    return {
        "progress": cfg.ot_progress * st["ds"],
        "speed": (v - abs(st["v_par"] - v) - 2 * abs(st["v_perp"])) * cfg.ot_speed_scale,
        **low_speed_terms(st["speed"], st["stalled_s"], cfg),
        "collision": -cfg.ot_collision * st["collision"],
        "lane_discipline": stay,
        "exceed": cfg.ot_exceed * st["exceed_new"],
        "overtake": cfg.ot_overtake * st["overtaken_new"],
    }


def sparse_reward(success: bool, collision: bool, cfg: EnvConfig) -> float:
    """Paper: 1 on the terminal step of a success, 0 otherwise (collision penalty is a knob, default 0)."""
    return cfg.success_reward * float(success) - cfg.collision_penalty * float(collision)


# =====================================================================================================
# Env, part 4: the gymnasium environment. Ego: highway-env's kinematic bicycle with a drag model;
# lead (overtake): keeps its lane at constant speed and swings laterally once the ego is within 20 m.
# =====================================================================================================

THROTTLES = (0.0, 0.3)
STEERS = (-0.2, -0.1, 0.0, 0.1, 0.2)  # positive steers left (increases heading) in both tasks


def action_to_controls(a: int) -> tuple[float, float]:
    """a = throttle index * 5 + steer index (authors' layout)."""
    return THROTTLES[a // 5], STEERS[a % 5]


def controls_to_action(throttle_idx: int, steer_idx: int) -> int:
    return throttle_idx * 5 + steer_idx


class Ego(Vehicle):
    """highway-env's bicycle model; the route tracks the lane, so skip the all-lanes search."""

    def on_state_update(self) -> None:
        pass


class DrivingEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "lane", split: str = "train", reward: str = "dense", seed: int | None = None,
                 render_mode: str | None = None, **overrides):
        check_choice("task", task, TASKS)
        check_choice("split", split, SPLITS)
        check_choice("reward", reward, REWARDS)
        self.task, self.split, self.reward_kind = task, split, reward
        self.cfg = build_dataclass(EnvConfig, overrides) if overrides else EnvConfig()
        cfg = self.cfg
        self.render_mode = render_mode
        self.routes = make_routes(task, split, cfg.lane_width)
        mpp = cfg.bev_metres / cfg.bev_size
        self.rasters = [Raster(r, mpp, cfg.marking_width, cfg.lane_width) for r in self.routes]
        n = cfg.bev_size
        self.observation_space = spaces.Dict({
            "bev": spaces.Box(0, 255, (3, n, n), np.uint8),
            "flags": spaces.Box(0.0, 1.0, (2,), np.float32),
            "goal": spaces.Box(-1e4, 1e4, (2,), np.float32),  # metres; routes are far shorter
        })
        self.action_space = spaces.Discrete(len(THROTTLES) * len(STEERS))
        self.dt = 1.0 / cfg.control_hz
        v_star = cfg.cruise_kmh / 3.6  # throttle 0.3 settles where gain * 0.3 = drag * v* + rolling
        self.throttle_gain = (cfg.drag * v_star + cfg.rolling) / THROTTLES[1]
        # markings in spawn-lane lateral coordinates; a wheel over one is a lane invasion
        n_lanes = len(self.routes[0].lanes[0])
        self.markings = [-cfg.lane_width / 2 + k * cfg.lane_width for k in range(n_lanes + 1)]
        self.route_index = 0
        self._seed = seed
        self._last_frame = None

    # ---- episode -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        super().reset(seed=seed)
        options = options or {}
        if "route" in options:
            self.route_index = int(options["route"]) % len(self.routes)
        else:
            self.route_index = int(self.np_random.integers(len(self.routes)))
        cfg, route = self.cfg, self.routes[self.route_index]
        self.route, self.raster = route, self.rasters[self.route_index]
        jitter = cfg.spawn_jitter * (self.np_random.uniform(-1, 1, 2) if not options.get("no_jitter") else np.zeros(2))
        pos, heading, self.seg = route.pose(route.s_spawn, jitter[0])
        self.road = Road(network=route.network)
        self.ego = Ego(self.road, pos, heading + 0.05 * jitter[1], 0.0)
        self.goal_xy, _, _ = route.pose(route.s_goal)
        self.t, self.stalled_s = 0, 0.0
        self.over_marking = False
        self.exceeded = self.overtaken = False
        if route.lead is not None:
            self.lead_s = route.s_spawn + route.lead["gap"]
            self.lead_d, self.lead_dir, self.lead_swinging = 0.0, 1.0, False
            self.lead_seg = 0
            self._place_lead()
        _, self.s, d = route.locate(self.ego.position, self.seg)
        st = self._measure(d, 0.0, collision=False, invasion=False)
        st.update(exceed=False, overtaken=False)
        return self._obs(st), self._info(st, terminated=False, reason="")

    def _place_lead(self) -> None:
        pos, lane_heading, self.lead_seg = self.route.pose(self.lead_s, self.lead_d)
        swing = self.lead_dir * self.cfg.lead_swing_steer if self.lead_swinging else 0.0
        self.lead_pos, self.lead_heading = pos, lane_heading + swing

    def _step_lead(self) -> None:
        cfg, v = self.cfg, self.route.lead["speed"]
        self.lead_swinging = self.lead_swinging or self._lead_gap() < cfg.lead_swing_trigger
        self.lead_s += v * self.dt
        if self.lead_swinging:  # heading offset of +-swing_steer, flipping at +-amplitude
            self.lead_d += self.lead_dir * v * math.sin(cfg.lead_swing_steer) * self.dt
            if abs(self.lead_d) >= cfg.lead_swing_amplitude:
                self.lead_d = math.copysign(cfg.lead_swing_amplitude, self.lead_d)
                self.lead_dir = -self.lead_dir
        self._place_lead()

    def _lead_gap(self) -> float:
        return self.lead_s - self.s

    def step(self, action):
        if not self.action_space.contains(action):
            raise RpwdError(f"action {action!r} is not in Discrete(10)")
        cfg, route = self.cfg, self.route
        throttle, steer = action_to_controls(int(action))
        prev = self.ego.position.copy()
        sub = self.dt / cfg.substeps
        for _ in range(cfg.substeps):
            v = self.ego.speed
            accel = self.throttle_gain * throttle - cfg.drag * v - (cfg.rolling if v > 0 else 0.0)
            self.ego.act({"acceleration": max(accel, -v / sub), "steering": steer * cfg.steer_gain})
            self.ego.step(sub)
        if route.lead is not None:
            self._step_lead()
        self.t += 1
        self.seg, s, d = route.locate(self.ego.position, self.seg)
        ds, self.s = s - self.s, s
        # events
        y = d  # spawn-lane lateral coordinate
        over = any(abs(y - m) < Vehicle.WIDTH / 2 for m in self.markings)
        invasion, self.over_marking = over and not self.over_marking, over
        if route.lead is None:
            collision = abs(d) > cfg.lane_width / 2  # centre over the kerb: the lane is left
        else:
            collision = bool(hw_utils.are_polygons_intersecting(
                self.ego.polygon(), self._lead_polygon(), np.zeros(2), np.zeros(2))[0])
        st = self._measure(d, ds, collision, invasion)
        st["distance"] = float(np.linalg.norm(self.ego.position - prev))
        exceed_new = route.lead is not None and not self.exceeded and st["lead_gap"] < 0
        self.exceeded |= exceed_new
        overtaken_new = (route.lead is not None and self.exceeded and not self.overtaken
                         and st["lead_gap"] <= -cfg.ot_overtake_ahead and abs(y) <= cfg.ot_overtake_centre)
        self.overtaken |= overtaken_new
        st.update(exceed=self.exceeded, overtaken=self.overtaken, exceed_new=exceed_new,
                  overtaken_new=overtaken_new, exceed_once=self.exceeded)
        # termination (paper Sec. term-criteria)
        near_goal = np.linalg.norm(self.ego.position - self.goal_xy) < cfg.success_radius
        success = near_goal and not collision and (route.lead is None or self.overtaken)
        self.stalled_s = self.stalled_s + self.dt if st["speed"] < cfg.stall_kmh / 3.6 else 0.0
        st["stalled_s"] = self.stalled_s
        reason = ("success" if success else "collision" if collision
                  else "stall" if self.stalled_s > cfg.stall_seconds
                  else "off_band" if route.lead is not None and not (-cfg.ot_band_right <= y <= cfg.lane_width + cfg.ot_band_left)
                  else "past_goal" if s > route.s_goal + cfg.success_radius
                  else "")
        st["success"] = success
        terminated = bool(reason)
        truncated = not terminated and self.t >= cfg.max_steps
        terms = (lane_dense_terms if route.lead is None else overtake_dense_terms)(st, cfg)
        dense = float(sum(terms.values()))
        sparse = sparse_reward(success, collision, cfg)
        info = self._info(st, terminated, reason)
        info.update(reward_dense=dense, reward_sparse=sparse, reward_terms=terms)
        reward = dense if self.reward_kind == "dense" else sparse
        return self._obs(st), reward, terminated, truncated, info

    def _lead_polygon(self) -> np.ndarray:
        c, s = math.cos(self.lead_heading), math.sin(self.lead_heading)
        pts = np.array([[-1, -1], [-1, 1], [1, 1], [1, -1], [-1, -1]]) * [Vehicle.LENGTH / 2, Vehicle.WIDTH / 2]
        return pts @ np.array([[c, s], [-s, c]]) + self.lead_pos

    def _measure(self, d: float, ds: float, collision: bool, invasion: bool) -> dict:
        cfg, ego = self.cfg, self.ego
        lane_heading = self.route.heading_at(self.seg, self.s)
        err = hw_utils.wrap_to_pi(ego.heading - lane_heading)
        v_par, v_perp = ego.speed * math.cos(err), ego.speed * math.sin(err)
        st = {"lateral_offset": d, "heading_error": float(err), "speed": float(ego.speed), "v_par": v_par,
              "v_perp": v_perp, "ds": ds, "collision": bool(collision), "lane_invasion": bool(invasion),
              "distance": 0.0, "stalled_s": self.stalled_s, "success": False}
        if self.route.lead is not None:
            st["spawn_offset"] = d
            st["lateral_offset"] = d - cfg.lane_width if d > cfg.lane_width / 2 else d  # nearest lane centre
            st["lead_gap"] = self._lead_gap()
        return st

    def _obs(self, st: dict) -> dict:
        cfg = self.cfg
        cls_map, frame = self.raster.view(self.ego.position, self.ego.heading, cfg.bev_size, cfg.bev_behind)
        if self.route.lead is not None:
            self.raster.draw_box(cls_map, frame, self.lead_pos, self.lead_heading, Vehicle.LENGTH, Vehicle.WIDTH)
        self.raster.draw_box(cls_map, frame, self.ego.position, self.ego.heading, Vehicle.LENGTH, Vehicle.WIDTH)
        bev = colorize(cls_map)
        self._last_frame = bev
        return {"bev": bev,
                "flags": np.array([st["collision"], st["lane_invasion"]], np.float32),
                "goal": goal_obs(self.goal_xy, self.ego.position, self.ego.heading)}

    def _info(self, st: dict, terminated: bool, reason: str) -> dict:
        route = self.route
        info = {k: st[k] for k in ("lateral_offset", "heading_error", "speed", "collision", "lane_invasion", "success")}
        info.update(
            distance=st["distance"],
            progress=float(np.clip((self.s - route.s_spawn) / route.length, 0.0, 1.0)),
            achieved_goal=self.ego.position.astype(np.float32).copy(),
            desired_goal=np.asarray(self.goal_xy, np.float32).copy(),
            heading=float(self.ego.heading), route=self.route_index, route_name=route.name,
            termination=reason, t=self.t)
        if route.lead is not None:
            info.update(lead_gap=st["lead_gap"], spawn_offset=st["spawn_offset"],
                        exceed=bool(st["exceed"]), overtaken=bool(st["overtaken"]))
        return info

    def render(self):
        return None if self._last_frame is None else self._last_frame.transpose(1, 2, 0).copy()


def make_env(task: str = "lane", split: str = "train", reward: str = "dense", seed: int | None = None,
             **overrides) -> DrivingEnv:
    """The public constructor: overrides are EnvConfig fields (e.g. bev_size=128)."""
    return DrivingEnv(task=task, split=split, reward=reward, seed=seed, **overrides)


gym.register("rpwd/Lane-v0", entry_point=DrivingEnv, kwargs={"task": "lane"})
gym.register("rpwd/Overtake-v0", entry_point=DrivingEnv, kwargs={"task": "overtake"})


# =====================================================================================================
# Env, part 5: hindsight relabelling (pure numpy) and scripted drivers that read only `info`.
# =====================================================================================================


def her_relabel(seq: dict, k: int = 4, horizon: int | None = 5, rng: np.random.Generator | None = None,
                success_radius: float = 2.0, success_reward: float = 1.0, collision_penalty: float = 0.0) -> list[dict]:
    """Return [seq, copy_1, ..., copy_k]. Each copy takes one desired goal g = achieved_goal[t'] with t'
    strictly after a random step t0 of the same episode and at most `horizon` steps later (None: any
    later step, the authors' variant). Reward is recomputed by the sparse success test (|achieved - g| <
    radius); the first relabelled success is terminal and `mask` is 0 after it and outside g's episode.

    seq: arrays over time T with achieved_goal (T, 2), desired_goal (T, 2), reward (T,), is_terminal (T,),
    is_first (T,), mask (T,), heading (T,) and observation keys (goal (T, 2) is rewritten to match)."""
    rng = rng if rng is not None else np.random.default_rng()
    T = len(seq["reward"])
    episode = np.cumsum(seq["is_first"].astype(bool))  # episode id within the sequence
    has_future = np.append(episode[1:] == episode[:-1], False)
    starts = np.flatnonzero(has_future)
    achieved = np.asarray(seq["achieved_goal"], np.float64)
    t_idx = np.arange(T)
    out = [seq]
    for _ in range(k):
        t0 = int(rng.choice(starts)) if len(starts) else int(rng.integers(T))
        same = episode == episode[t0]
        last = int(t_idx[same].max())
        hi = last if horizon is None else min(last, t0 + horizon)
        tg = int(rng.integers(t0 + 1, hi + 1)) if hi > t0 else t0
        g = achieved[tg]
        hit = same & (np.linalg.norm(achieved - g, axis=-1) < success_radius) & ~seq["is_first"].astype(bool)
        t_s = int(np.flatnonzero(hit)[0]) if hit.any() else tg
        copy = dict(seq)
        copy["desired_goal"] = np.broadcast_to(g, achieved.shape).astype(np.asarray(seq["desired_goal"]).dtype)
        reward = np.zeros(T, np.asarray(seq["reward"]).dtype)
        reward[t_s] = success_reward
        if collision_penalty and "flags" in seq:
            reward -= collision_penalty * np.asarray(seq["flags"])[:, 0] * (t_idx <= t_s)
        copy["reward"] = reward
        terminal = np.zeros(T, np.asarray(seq["is_terminal"]).dtype)
        terminal[t_s] = 1
        copy["is_terminal"] = terminal
        if "is_last" in seq:
            copy["is_last"] = terminal.copy()
        copy["mask"] = (np.asarray(seq["mask"]) * (same & (t_idx <= t_s))).astype(np.asarray(seq["mask"]).dtype)
        if "goal" in seq:
            copy["goal"] = goal_obs(g, achieved, np.asarray(seq["heading"]))
        out.append(copy)
    return out


def _nearest_steer(cmd: float) -> int:
    return int(np.argmin([abs(cmd - s) for s in STEERS]))


def scripted_lane_action(info: dict, offset: float | None = None, k_d: float = 0.12, k_h: float = 0.9) -> int:
    """Lane keeping from privileged info: steer against lateral offset and heading error, full throttle."""
    d = info["lateral_offset"] if offset is None else offset
    return controls_to_action(1, _nearest_steer(-k_d * d - k_h * info["heading_error"]))


def scripted_overtake_action(info: dict, lane_width: float = 4.0, pull_out: float = 15.0, pull_in: float = 10.0) -> int:
    """Follow the spawn lane, move to the passing lane when the lead is within `pull_out` m, and come
    back once `pull_in` m ahead of it. Reads lead_gap and spawn_offset from info."""
    gap = info["lead_gap"]
    target = lane_width if -pull_in < gap < pull_out else 0.0
    return scripted_lane_action(info, offset=info["spawn_offset"] - target)


def scripted_action(task: str, info: dict) -> int:
    return scripted_lane_action(info) if task == "lane" else scripted_overtake_action(info)


def run_episode(env: DrivingEnv, policy, route: int | None = None, seed: int | None = None, frames: bool = False) -> dict:
    """Roll one episode; policy(obs, info) -> action. Returns the info trace and (optionally) frames."""
    obs, info = env.reset(seed=seed, options=None if route is None else {"route": route})
    infos, shots, total = [info], [obs["bev"]] if frames else [], 0.0
    done = False
    while not done:
        obs, r, term, trunc, info = env.step(policy(obs, info))
        total += r
        infos.append(info)
        if frames:
            shots.append(obs["bev"])
        done = term or trunc
    return {"infos": infos, "frames": shots, "return": total, "success": bool(infos[-1]["success"]),
            "termination": infos[-1]["termination"]}


# =====================================================================================================
# Bench and render stages.
# =====================================================================================================


def _time_steps(env, n: int, rng, act) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc, _ = env.step(act(rng))
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t) / n


def bench_env(steps: int = 2000, repeats: int = 3, size: int = 64) -> dict:
    """Env steps/s (sim + BEV) of both tasks, side by side with highway-env racetrack-v0 rendering a
    GrayscaleObservation of the same size, interleaved over repeats; medians reported."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import highway_env  # noqa: F401  (registers racetrack-v0)
    ref = gym.make("racetrack-v0", config={
        "observation": {"type": "GrayscaleObservation", "observation_shape": (size, size), "stack_size": 1,
                        "weights": [0.2989, 0.5870, 0.1140]},
        "policy_frequency": 10, "simulation_frequency": 20})
    envs = {"lane": make_env("lane", bev_size=size), "overtake": make_env("overtake", bev_size=size),
            "racetrack-v0+GrayscaleObservation": ref}
    acts = {"lane": lambda r: int(r.integers(10)), "overtake": lambda r: int(r.integers(10)),
            "racetrack-v0+GrayscaleObservation": lambda r: ref.action_space.sample()}
    times: dict[str, list[float]] = {k: [] for k in envs}
    for rep in range(repeats):
        for name, env in envs.items():
            times[name].append(_time_steps(env, steps, np.random.default_rng(rep), acts[name]))
    med = {k: float(np.median(v)) for k, v in times.items()}
    ref_t = med["racetrack-v0+GrayscaleObservation"]
    return {"bev_size": size, "steps_per_repeat": steps, "repeats": repeats,
            "ms_per_step": {k: round(v * 1e3, 4) for k, v in med.items()},
            "steps_per_s": {k: round(1 / v, 1) for k, v in med.items()},
            "speedup_vs_racetrack": {k: round(ref_t / med[k], 2) for k in ("lane", "overtake")},
            "reference_config": "racetrack-v0, GrayscaleObservation, policy 10 Hz, simulation 20 Hz (2 substeps, as rpwd)"}


def machine_info() -> dict:
    import platform
    import torch
    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "date": time.strftime("%Y-%m-%d")}


def render_strip(task: str, split: str, route: int = 0, n_frames: int = 8, seed: int = 0, scale: int = 2,
                 **overrides) -> np.ndarray:
    """A scripted episode's BEV frames, evenly spaced, side by side: (H*scale, n*(W*scale+2), 3) RGB."""
    env = make_env(task, split, "dense", **overrides)
    ep = run_episode(env, lambda o, i: scripted_action(task, i), route=route, seed=seed, frames=True)
    idx = np.linspace(0, len(ep["frames"]) - 1, n_frames).round().astype(int)
    tiles = [np.kron(ep["frames"][i].transpose(1, 2, 0), np.ones((scale, scale, 1), np.uint8)) for i in idx]
    sep = np.full((tiles[0].shape[0], 2, 3), 255, np.uint8)
    return np.concatenate(sum([[t, sep] for t in tiles], [])[:-1], axis=1)


# =====================================================================================================
# main(): python rpwd.py --stage render|bench ...
# =====================================================================================================


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        sys.stderr.write(f"rpwd: error: {message}\n")
        sys.exit(2)


def parse_args(argv=None):
    p = _Parser(description="rpwd: reward-privileged world-model distillation on highway-env")
    p.add_argument("--stage", default="teacher", choices=["render", "bench"])
    p.add_argument("--task", default="lane", choices=TASKS)
    p.add_argument("--split", default="train", choices=SPLITS)
    p.add_argument("--route", type=int, default=0)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output root (default: runs/ next to rpwd.py)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. env.bev_size=128")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        out = Path(args.out) if args.out else ROOT / "runs"
        cfg = load_config(args.preset, args.task, "dense", args.set)
        env_kw = dataclasses.asdict(cfg.env)
        if args.stage == "render":
            strip = render_strip(args.task, args.split, route=args.route, seed=args.seed, **env_kw)
            path = out / "render" / f"{args.task}_{args.split}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
            print(f"wrote {path}")
        elif args.stage == "bench":
            result = {"command": "python rpwd.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                      "machine": machine_info(), "env": bench_env(size=cfg.env.bev_size)}
            path = out / "bench" / "bench.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(result, indent=2))
            print(json.dumps(result["env"], indent=2))
            print(f"wrote {path}")
    except RpwdError as e:
        sys.stderr.write(f"rpwd: error: {e}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
