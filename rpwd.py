"""rpwd: reward-privileged world-model distillation, in one file.

A DreamerV3-style *teacher* learns a world model from a dense, privileged driving reward. A *student*
trained only on the sparse task reward has its world model pulled toward the frozen teacher's latent
dynamics; its policy never imitates the teacher. The paper ran CARLA; rpwd runs the same experiment on
highway-env roads with a semantic bird's-eye view (BEV) rendered by OpenCV, on a laptop CPU.

Copy-paste commands (from the repository root):

    pip install -r requirements.txt
    python -m pytest -q test_rpwd.py
    python rpwd.py --stage teacher                              # dense-reward lane teacher (cpu preset)
    python rpwd.py --stage student --method sparse_d            # the paper's student, from that teacher
    python rpwd.py --stage eval --run runs/lane/sparse_d/seed0  # seen + unseen routes -> eval.json
    python rpwd.py --stage compare --run runs/lane/sparse_d/seed0 --against results/runs/lane/sparse_d/seed0
    python rpwd.py --stage explore                              # how often a random driver meets the goal -> results/explore.json
    python rpwd.py --stage render --task lane --split train     # a PNG strip of BEV frames
    python rpwd.py --stage bench                                # env, collection, update speed, GFLOP, peak RSS -> results/bench/
    python rpwd.py --stage notebook                             # tutorial.ipynb with its outputs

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

    phi      sparse_d_code only: the released code's bisimulation head on the deter (the pair term).
    bf16     bfloat16 autocast of matmuls and convs; "auto" uses it only on CPUs with AMX/AVX512-BF16 units.

Sections, in run order: config -> env (roads, BEV renderer, rewards, HER) -> replay -> networks -> losses ->
agent -> training -> evaluation/report/matrix -> bench/explore/render/notebook -> main().
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import re
import signal
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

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
TWOHOT_SPACES = ("symlog", "symexp")  # model.twohot (see TwoHot)


class RpwdError(ValueError):
    """Bad input: the CLI prints it as one line and exits non-zero."""


def check_choice(name: str, value: Any, choices) -> None:
    if value not in choices:
        raise RpwdError(f"unknown {name} {value!r}; choose one of: {', '.join(map(str, choices))}")


def check_at_least(name: str, value, lo=1) -> None:
    if not value >= lo:  # (so a NaN fails too)
        raise RpwdError(f"{name} must be >= {lo}, got {value}")


def as_names(value) -> tuple:
    """A Python caller's tasks=, methods= or seeds= as a tuple: one name or seed alone ("lane", 3) is that one,
    as on the CLI (`--tasks lane`, `--seeds 3`), not the characters of the name; None stays None."""
    if value is None or isinstance(value, tuple):
        return value
    return (value,) if isinstance(value, (str, int, np.integer)) else tuple(value)


def read_json(path: Path) -> Any:
    """A JSON file the kit wrote (eval.json, argv.json, summary.json); one cut short or edited into bad JSON fails
    with its path, not a traceback."""
    try:
        return json.loads(Path(path).read_text())
    except ValueError as e:  # json's JSONDecodeError and a non-UTF-8 file's UnicodeDecodeError
        raise RpwdError(f"unreadable {path} ({type(e).__name__}: {e}); rerun the stage that wrote it") from None


# =====================================================================================================
# Config: typed dataclasses are the source of truth; configs.yaml holds named blocks merged in order
# (defaults -> preset -> task -> the preset's block for that task -> method), then --set key=value overrides.
# =====================================================================================================


@dataclass
class EnvConfig:
    # Observation
    bev_size: int = 64  # H = W of the BEV (32 in the cpu preset, 128 in the paper preset)
    bev_metres: float = 40.0  # lane: side of the square view, a 20 m high camera with a 90 deg lens in CARLA
    bev_behind: float = 0.25  # lane: fraction of the view behind the ego, so it sees more road ahead
    # overtake: the authors' camera (10 m up, 110 deg) saw about 28 m; 0.875 m a pixel at 32 px (1.25 m at 40 m),
    # so the ego's place in its lane shows. 35% behind: the lead stays in view until 9.8 m behind the ego, past
    # the 8 m at which the overtake counts and the pull back starts (at 25% of 24 m it left the view at 6 m),
    # and 18.2 m ahead, before the passing window opens at ot_early_dist
    ot_bev_metres: float = 28.0
    ot_bev_behind: float = 0.35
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
    success_radius: float = 2.0  # m of the goal; on overtake the goal line across the band counts too
    # Sparse reward (paper: 1 and 0; authors' code: 200 and -150 for lane following)
    success_reward: float = 1.0
    collision_penalty: float = 0.0
    # Lane dense reward (authors' constants; the paper gives the terms and +200)
    lane_centre: float = 10.0  # -c * min(|d|, 2)^2 (authors: 40, with which the cpu-budget teacher stood still)
    lane_heading: float = 100.0  # -c * min(|psi| / pi, 0.5)^2
    lane_speed: float = 1.0  # c * (1 - |v_par - v*| / v*) - c * |v_perp|
    lane_invasion: float = 20.0  # per event
    lane_collision: float = 500.0  # per event
    lane_progress: float = 60.0  # per metre of route progress
    lane_goal: float = 200.0
    low_speed: float = 2.0  # per step below stall_kmh
    stall_penalty: float = 50.0  # per step once stalled longer than stall_seconds
    # Overtake dense reward. The per-step terms must not drown beside the +-200..500 events: with 2 per metre
    # and -1 per step (the former defaults) no cpu-preset teacher passed the lead in 32 000 and 40 000 env steps
    ot_speed_target: float = 5.0  # m/s
    ot_speed_scale: float = 0.5  # (v* - |v_par - v*| - 2 |v_perp|) * scale
    ot_progress: float = 60.0  # per metre of progress along the route (authors' code: 60 per metre to the goal)
    ot_collision: float = 500.0  # paper; the authors' code used 50
    ot_stay: float = 0.3  # +-c / (0.5 + |dy|) lane-discipline shaping
    # lane changes with the lead further ahead than this are early (authors' code: 10 m). 16 m here: a lane
    # change takes about 3 s at cruise, so from 10 m (1.4 s before bumper contact at the closing speed of
    # 3.5 m/s) no pull-out clears the lead, and the window's reward for the passing lane came too late to learn
    ot_early_dist: float = 16.0
    # True: in the passing window the lane to keep is the passing lane (authors' code: "penalize vehicle staying
    # in the lane when overtaking"), and the ot_centre pull into the lane to keep applies on every step.
    # False: the window is free of lane discipline and the pull starts past it
    ot_pass_lane: bool = True
    # -c * min(|dy|, lane width) from the lane to keep: the authors' base reward follows waypoints of the spawn
    # lane, so it pulls the ego back after the pass; without it a teacher stayed left
    ot_centre: float = 2.0
    # -c per step: following the lead to the goal takes twice the steps of passing it, and progress pays per
    # metre, not per second, so without this term following earns about as much as the full manoeuvre
    ot_time: float = 10.0
    ot_return: float = 2.0  # the pull's c past the window: the pull back into the spawn lane after the pass
    # at the goal line with the overtake complete: the goal lies in the spawn lane (authors' code: +200 "destination
    # reached"). Crossing the line in the passing lane is a success (the paper's metric) but earns no bonus: a
    # terminal reason to come back, which train.terminal_frac lets the reward head learn where the one-step
    # ot_overtake bonus was never learnt. At 500 it brought no return in three teachers (results/variants)
    ot_goal: float = 0.0
    ot_exceed: float = 200.0
    ot_overtake: float = 200.0
    # True: ot_overtake is paid as the ego comes back, not on the one step it is within ot_overtake_centre of the
    # spawn lane's centre (sub-pixel at 0.875 m a pixel, so no teacher's reward head learnt it: 20 where 224 came,
    # results/measured.md). Past the window, each step pays ot_overtake x the metres newly gained toward that
    # line / (lane_width - ot_overtake_centre), counted from where the ego was when the window closed; the
    # overtake's step pays what is left, so the sum is ot_overtake exactly as before, and staying out earns none
    ot_overtake_spread: bool = False
    ot_overtake_ahead: float = 8.0  # m ahead of the lead ...
    ot_overtake_centre: float = 0.68  # ... and this close to the spawn lane centre
    # success is reaching the goal line, in either lane (paper's metric, authors' sparse reward); True also demands
    # the overtake
    ot_success_needs_overtake: bool = False
    ot_band_right: float = 2.0  # leaving [-right, lane_width + left] around the spawn lane ends it
    ot_band_left: float = 2.0
    # -c on leaving the band: both its edges are road edges (centre over the kerb), which the lane task counts as
    # a collision; at 0 leaving the road ended the episode for free, and the teachers drifted off it
    ot_off_band: float = 500.0
    # -c * (1 - ttc / ot_ttc_seconds) per step while closing on the lead's rear in its lane with a time-to-
    # collision ttc below ot_ttc_seconds (the paper names time-to-collision among the privileged dense terms). The
    # crash itself is one terminal step in ~300, which the world model does not foresee (results/measured.md); the
    # approach is ~30 steps of it, each a reward the reward head learns like any other
    ot_ttc: float = 0.0
    ot_ttc_seconds: float = 3.0
    # Lead vehicle (authors' code: steer 0.04 flipping at +-0.2 m, triggered within 20 m)
    lead_swing_steer: float = 0.04  # rad of heading offset while swinging
    lead_swing_amplitude: float = 0.2
    lead_swing_trigger: float = 20.0


@dataclass
class ModelConfig:
    cnn_depth: int = 16  # channels of the first conv; doubled at each stride-2 layer down to 4x4
    vec_units: int = 16  # MLP for the vector inputs (flags, goal), after symlog
    deter: int = 256  # GRU state h_t
    stoch: int = 16  # S categorical variables ...
    classes: int = 16  # ... of K classes each
    hidden: int = 256  # RSSM input/prior/posterior MLP width
    units: int = 256  # reward, continuation, actor and critic MLP width
    layers: int = 2  # ... and depth
    unimix: float = 0.01  # mix 1% uniform into every categorical (latents and actor)
    bins: int = 255  # two-hot bins for reward and critic
    twohot: str = "symlog"  # symlog | symexp: how those heads' bins read as values (see TwoHot)


@dataclass
class TrainConfig:
    env_steps: int = 30_000  # total environment steps of the run
    prefill: int = 2_000  # random-action steps before the first update
    batch_size: int = 16
    seq_len: int = 32
    train_ratio: float = 64.0  # replayed steps per env step (paper's meaning): updates = ratio / (B * T)
    replay_capacity: int = 100_000
    prioritized: bool = False
    alpha: float = 0.7  # priority exponent
    beta: float = 0.7  # importance-weight exponent
    # fraction of each batch's sequences drawn among those holding a terminal step. A collision or the goal
    # is ~0.3-0.7% of the steps: at the cpu preset's 2 625 updates an overtake teacher's world model predicted,
    # on the very collision steps it trained on, a reward of +9 (seen: -485) and continuation 0.99 (seen: 0),
    # so imagination never shows a crash (results/measured.md)
    terminal_frac: float = 0.0
    # fraction drawn among sequences holding a nonzero reward: a sparse student's goals and crashes, which are
    # at most 7 of every 1 000 steps its batches show even with terminal_frac 0.25 (most terminal steps are exits
    # and stalls, reward 0), so its reward head never predicts its goal. At 0.25 the head learns the goal but
    # also a goal rate 16x the replay's, reward where none comes, which the actor chases: default 0 (session 31)
    reward_frac: float = 0.0
    # True: the reward and continuation losses weight each sequence by u / q, its probability under uniform replay
    # over its probability under the terminal_frac / reward_frac draw, so the heads learn the replay's own goal and
    # crash rates while the image, vector and KL losses, the latent the heads read, still train on the oversampled
    # sequences. Needs uniform replay (train.prioritized false)
    unbias_heads: bool = False
    horizon: int = 15  # imagination steps
    gamma: float = 0.997  # 1 - 1/333
    lam: float = 0.95
    free_nats: float = 1.0
    image_scale: float = 1.0
    vec_scale: float = 1.0
    reward_loss_scale: float = 1.0
    cont_scale: float = 1.0
    dyn_scale: float = 0.5
    rep_scale: float = 0.1
    reward_scale: float = 1.0  # multiplies the env reward before the reward head (paper teacher: 100)
    wm_lr: float = 1e-4
    wm_eps: float = 1e-8
    wm_clip: float = 1000.0
    ac_lr: float = 3e-5
    # > 0: the actor's learning rate moves linearly from ac_lr (end of prefill) to this (env_steps), for a policy
    # that still swings late in a run; 0 keeps ac_lr throughout (the paper's). On the cpu preset's overtake
    # teacher (3e-4 -> 3e-5) no seed overtook and two rammed: the preset's teachers learn to pass only in their
    # last 5 000 env steps, when this rate is already low (results/measured.md)
    ac_lr_end: float = 0.0
    ac_eps: float = 1e-5
    ac_clip: float = 100.0
    entropy: float = 3e-4
    slow_rate: float = 0.02  # slow critic EMA rate
    slowreg: float = 1.0  # critic regulariser toward the slow critic
    # weight of the critic's replay loss (DreamerV3's later "repval", 0.3 there; the authors' 2023 agent has none):
    # the critic also regresses, on the replay's own states, lambda-returns over the replay's real rewards,
    # bootstrapped with the imagined return from each state. Real rewards reach T steps back per update, not 15
    repval: float = 0.0
    retnorm_decay: float = 0.99
    eval_every: int = 5_000  # env steps between short evaluations
    eval_episodes: int = 3
    # the final evaluation's (--stage eval, the matrix) episodes per route and policy mode; the spawn jitter
    # (0.3 m, 0.015 rad) differs in each. 5: 60 / 45 episodes of each mode on lane's seen / unseen routes, 30 / 20 on overtake's
    eval_per_route: int = 5
    log_every: int = 1_000  # env steps between metrics rows
    ckpt_every: int = 250  # updates between checkpoints (and one at the end) ...
    ckpt_minutes: float = 3.0  # ... and at most this much wall clock apart, so a kill loses minutes, not a run
    # True: the run's agent is the one of the training evaluation (every eval_every env steps, on the seen routes)
    # that earned the most return of the run's own reward, kept in best.pt; --stage eval, the report and a student's
    # default teacher read it. For a policy that still swings between evaluations (the overtake teachers: one
    # evaluation completes the overtake, the next stays out) the final checkpoint is one draw of it
    keep_best: bool = False
    envs: int = 1  # environments stepped in one process with one batched policy forward per step
    # teacher only (METHODS: demos): the first N of the envs are driven by the task's scripted driver, taking a
    # uniformly random action with probability scripted_eps, so the teacher's replay holds a manoeuvre its own
    # exploration may never find (the overtake's return to the spawn lane); its evaluations and train/success
    # count only the agent's own episodes. A student never sees a scripted driver
    scripted_envs: int = 0
    scripted_eps: float = 0.3
    threads: int = 2
    # argv.json's guest_gflop_s / guest_gflop_s_end: one 2048² fp32 matmul's GFLOP/s as the command begins and ends
    # (0.5-0.7 s each on the 2-core Zen 3 EPYC without bf16 units; the same arithmetic ran at 0.40-1.77x its recorded
    # wall clock on one kind of guest, so a time needs it). The smoke preset, whose runs take seconds, skips it
    guest_reading: bool = True
    # bf16 autocast of the network matmuls and convs: "auto" turns it on only where it is fast (a CPU with
    # AMX or AVX512-BF16, a CUDA device with bf16); without those units it is ~2.5x slower than fp32
    bf16: str = "auto"  # auto | true | false


@dataclass
class MethodConfig:
    """One row of the method table (see METHODS): what the student sees and what pulls on it."""
    reward: str = "dense"  # env reward the agent trains on
    her: bool = False  # relabelled copies in replay
    distill: bool = False  # world-model latent alignment toward the frozen teacher
    init_from_teacher: bool = False  # ablation: start the world model from the teacher's weights
    policy_distill: bool = False  # ablation: KL(teacher actor || student actor) on replay states
    code_distill: bool = False  # the released code's extra imagination terms (see code_distill_losses)
    demos: bool = False  # train.scripted_envs applies (the privileged teacher); a student's replay is its own

    @property
    def sparse_reward(self) -> bool:  # the run trains on the sparse reward (METHOD_READS: its knobs apply)
        return self.reward == "sparse"

    @property
    def uses_teacher(self) -> bool:  # the run loads the frozen teacher (cfg.teacher, --teacher, or its default path)
        return self.distill or self.init_from_teacher or self.policy_distill


@dataclass
class DistillConfig:
    post_deter: float = 1.0  # MSE(student h_t, teacher h_t), posterior path
    post_stoch: float = 1.0  # KL(teacher posterior || student posterior)
    prior_deter: float = 1.0  # MSE of the one-step open-loop deter (the prior path, see RSSM.observe)
    prior_stoch: float = 1.0  # KL(teacher prior || student prior)
    # the two deter terms' reduction over the deter's D elements. "mean": an MSE, as the spec and the paper's appendix
    # name it and as the released code computes it (jnp.mean). "sum": the squared L2 norm of the paper's equation,
    # D times as heavy (128x at the cpu preset, 4096x at the paper's sizes), the kit's form before this knob. The
    # KLs sum over the S variables under both, as in the released code (DreamerV3's Independent categoricals)
    deter_norm: str = "mean"  # mean | sum
    policy: float = 1.0  # sparse_pd only: weight of KL(teacher actor || student actor)
    # sparse_d_code only: the released code's second world-model step (dreamerv3.yaml loss_scales)
    imag_reward: float = 0.5  # bisim_imag_reward_mse: MSE(student reward head, teacher reward head)
    imag_next_kl: float = 0.1  # bisim_imag_next_kl: KL(teacher next prior || student next prior)
    imag_next_deter: float = 0.1  # bisim_imag_next_deter: MSE of the next deter (mean over elements)
    pair: float = 0.5  # bisim_pair: Huber of the calibrated phi gap against the teacher's bisimulation target
    pair_dim: int = 128  # bisim_dim: width of the phi head's output
    pair_steps: int = 4  # bisim_ms_steps: K steps of teacher reward and transition gaps in the target
    pair_gamma: float = 0.99  # bisim_gamma (transition term) and bisim_ms_gamma (per step of the window)
    pair_alpha_r: float = 1.0  # bisim_alpha_r: weight of the reward gap
    pair_clip: float = 10.0  # bisim_target_clip: the EMA-normalised target is clipped to [0, clip]


@dataclass
class HerConfig:
    k: int = 4  # relabelled copies per sampled sequence
    horizon: int = 5  # future window; 0 means any later step of the episode (authors' code)
    # relabel only with goals at least this far (m) from the start step, masking out a copy whose window holds
    # none (logged as her/used); 0: the paper's HER. At cruise the car covers 0.55 m a step, 2.8 m in 5
    min_goal_dist: float = 0.0
    # True: a copy's steps after its relabelled success leave every loss (the kit's HER). False (the released
    # her_wrapper.py): only the terminal flag moves there; the episode's later steps, a crash included, stay in
    # the copy with their own terminals and penalties. Copies end within a few steps of t0, before any crash, so
    # with True a lane HER batch showed the world model 4-5x fewer crashes than a plain one (results/measured.md)
    mask_after_success: bool = True


@dataclass
class Config:
    task: str = "lane"
    method: str = "dense"
    preset: str = "cpu"
    seed: int = 0
    device: str = "cpu"
    out: str = "runs"
    teacher: str = ""  # teacher checkpoint or run directory; default runs/<task>/dense/seed<seed>/best.pt (train.keep_best) or checkpoint.pt
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    method_cfg: MethodConfig = field(default_factory=MethodConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    her: HerConfig = field(default_factory=HerConfig)


# The method table: every flag and what it means. configs.yaml's `methods` blocks carry the same rows.
METHODS = {
    "dense": MethodConfig(reward="dense", demos=True),
    "sparse": MethodConfig(reward="sparse"),
    "sparse_her": MethodConfig(reward="sparse", her=True),
    "sparse_d": MethodConfig(reward="sparse", distill=True),
    "sparse_d_her": MethodConfig(reward="sparse", her=True, distill=True),
    # the authors' released student (agent_student_bisim.py): sparse_d plus a second world-model step on
    # imagined rollouts that pulls the student's reward head toward the teacher's dense one
    "sparse_d_code": MethodConfig(reward="sparse", distill=True, code_distill=True),
    "sparse_init": MethodConfig(reward="sparse", init_from_teacher=True),
    "sparse_pd": MethodConfig(reward="sparse", policy_distill=True),
}


def _field_types(cls) -> dict[str, Any]:
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    return {k: eval(v, globals()) if isinstance(v, str) else v for k, v in hints.items()}


def _coerce(key: str, value: Any, typ: Any) -> Any:
    """Check one value against its dataclass type; ints are accepted where floats are asked for, and whole floats
    where ints are (`--set train.env_steps=5e4` reads as 50000.0)."""
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if typ is str and isinstance(value, bool):  # YAML reads `true` as a bool; str knobs like train.bf16 take it
        return str(value).lower()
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
        value = yaml.safe_load(raw)
        if isinstance(value, str):  # YAML 1.1 reads 3e-4 as a string; numbers should be numbers
            try:
                value = float(value)
            except ValueError:
                pass
        out = merge(out, nested(key.strip(), value))
    return out


def nested(key: str, value) -> dict:
    """'train.env_steps', 5000 -> {'train': {'env_steps': 5000}}."""
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def as_overrides(overrides: dict | list | tuple | None) -> dict:
    """load_config's overrides -> a nested dict: a list of --set's 'key=value' strings, or a dict, nested
    ({'train': {'env_steps': 5000}}) or with --set's dotted keys ({'train.env_steps': 5000})."""
    if isinstance(overrides, (list, tuple)):
        return parse_sets(list(overrides))
    if overrides is not None and not isinstance(overrides, dict):
        raise RpwdError(f"overrides must be a dict or a list of 'key=value' strings, got {type(overrides).__name__} "
                        f"{overrides!r}")
    out: dict = {}
    for key, value in (overrides or {}).items():
        out = merge(out, nested(str(key), value))
    return out


def _at_least(lo):
    return f">= {lo}", lambda v: v >= lo


def _above(lo):
    return f"> {lo}", lambda v: v > lo


def _within(lo, hi):
    return f"in [{lo}, {hi}]", lambda v: lo <= v <= hi


# the range of every numeric knob whose wrong value would otherwise surface as a traceback deep in training (a
# modulo by zero at the first log row, an empty stack in imagination) or as a run that trains on nonsense (a
# discount of 1.5, a negative learning rate). load_config checks them after the merge; a NaN fails every test.
# Reward constants are left free: their sign is the user's choice
CONFIG_BOUNDS = {
    "seed": _at_least(0),  # numpy's generators take no negative seed
    "env.bev_size": _at_least(1), "env.max_steps": _at_least(1), "env.substeps": _at_least(1), "env.control_hz": _above(0),
    "env.bev_metres": _above(0), "env.ot_bev_metres": _above(0),
    "env.bev_behind": _within(0, 1), "env.ot_bev_behind": _within(0, 1),
    **{f"model.{k}": _at_least(1) for k in ("cnn_depth", "vec_units", "deter", "stoch", "classes", "hidden", "units")},
    "model.layers": _at_least(0), "model.bins": _at_least(2), "model.unimix": _within(0, 1),
    **{f"train.{k}": _at_least(1) for k in ("env_steps", "batch_size", "seq_len", "replay_capacity", "horizon",
                                            "eval_every", "eval_episodes", "eval_per_route", "log_every",
                                            "ckpt_every", "envs", "threads")},
    "train.prefill": _at_least(0), "train.train_ratio": _at_least(0),
    "train.alpha": _at_least(0), "train.beta": _within(0, 1),
    "train.gamma": _within(0, 1), "train.lam": _within(0, 1), "train.free_nats": _at_least(0),
    **{f"train.{k}": _at_least(0) for k in ("image_scale", "vec_scale", "reward_loss_scale", "cont_scale",
                                            "dyn_scale", "rep_scale", "entropy", "slowreg", "repval", "ac_lr_end")},
    **{f"train.{k}": _above(0) for k in ("reward_scale", "wm_lr", "wm_eps", "wm_clip", "ac_lr", "ac_eps", "ac_clip",
                                         "ckpt_minutes")},
    "train.slow_rate": _within(0, 1), "train.retnorm_decay": _within(0, 1), "train.scripted_eps": _within(0, 1),
    **{f"distill.{k}": _at_least(0) for k in ("post_deter", "post_stoch", "prior_deter", "prior_stoch", "policy",
                                              "imag_reward", "imag_next_kl", "imag_next_deter", "pair",
                                              "pair_alpha_r")},
    "distill.pair_dim": _at_least(1), "distill.pair_steps": _at_least(1), "distill.pair_gamma": _within(0, 1),
    "distill.pair_clip": _above(0),
    "her.k": _at_least(0), "her.horizon": _at_least(0), "her.min_goal_dist": _at_least(0),
}


def check_bound(key: str, value) -> None:
    text, ok = CONFIG_BOUNDS[key]
    if not ok(value):
        raise RpwdError(f"{key} must be {text}, got {value}")


def check_bounds(cfg) -> None:
    """Each CONFIG_BOUNDS knob in its range, and a view the encoder can halve down to 4 x 4."""
    for key in CONFIG_BOUNDS:
        check_bound(key, functools.reduce(getattr, key.split("."), cfg))
    size = cfg.env.bev_size
    if size < 8 or size & (size - 1):  # _conv_stack halves it to 4 x 4: a power of two from 8
        raise RpwdError(f"env.bev_size must be a power of two >= 8 (the encoder halves it down to 4 x 4), got {size}")


def batch_plan(cfg) -> tuple[int, int, int]:
    """(sequences drawn from replay, copies of each, replayed steps) per update: HER's k relabelled copies count
    toward train.batch_size, so an update costs the same compute with or without it; train_ratio counts the steps."""
    k_plus_1 = cfg.her.k + 1 if cfg.method_cfg.her else 1
    base_batch = max(1, cfg.train.batch_size // k_plus_1)
    return base_batch, k_plus_1, base_batch * k_plus_1 * cfg.train.seq_len


def cpu_note(cfg) -> str:
    """A line for a run whose sizes are a GPU's, asked for on a CPU: the paper preset's first progress line after
    its prefill would come only once its first update is done, so without it a CPU run looks hung (and on a 2-core
    24 GB box that update ran out of memory: results/measured.md, session 69)."""
    if cfg.preset != "paper" or cfg.device.startswith("cuda"):
        return ""
    m, tr = cfg.model, cfg.train
    updates = max(0, tr.env_steps - tr.prefill) * tr.train_ratio / batch_plan(cfg)[2]
    return (f"the paper preset is sized for a GPU (deter {m.deter}, {m.layers} x {m.units} MLPs, {updates:,.0f} updates "
            f"of {tr.batch_size} x {tr.seq_len} at {cfg.env.bev_size} px); on a CPU box with 24 GB one update did "
            f"not fit in memory: --device cuda, or --preset cpu here")


def check_config(cfg) -> None:
    """Every choice, range and cross-knob rule of a Config: load_config runs it after the merge, and train() again
    for a Config made or changed in code (dataclasses.replace in a notebook)."""
    check_choice("method", cfg.method, METHODS)
    check_choice("device", cfg.device.split(":")[0], ("cpu", "cuda"))
    check_choice("method_cfg.reward", cfg.method_cfg.reward, REWARDS)
    check_choice("train.bf16", cfg.train.bf16, BF16_CHOICES)
    check_choice("model.twohot", cfg.model.twohot, TWOHOT_SPACES)
    check_choice("distill.deter_norm", cfg.distill.deter_norm, DETER_NORMS)
    check_bounds(cfg)
    if not 0 <= cfg.train.scripted_envs < cfg.train.envs:  # at least one env for the agent's own episodes
        raise RpwdError(f"train.scripted_envs must be in [0, train.envs - 1] = [0, {cfg.train.envs - 1}], "
                        f"got {cfg.train.scripted_envs}")
    if cfg.teacher and not cfg.method_cfg.uses_teacher:  # else it would sit unread in config.yaml
        raise RpwdError(f"method {cfg.method} reads no teacher: drop --teacher / teacher=")
    tr = cfg.train
    if tr.unbias_heads and tr.prioritized:
        raise RpwdError("train.unbias_heads weights against uniform replay; it needs train.prioritized false")
    if min(tr.terminal_frac, tr.reward_frac) < 0 or tr.terminal_frac + tr.reward_frac > 1:
        raise RpwdError(f"train.terminal_frac and train.reward_frac are shares of one batch: each >= 0, their sum "
                        f"<= 1, got {tr.terminal_frac} and {tr.reward_frac}")
    base_batch, k_plus_1, per_update = batch_plan(cfg)
    updates = max(0, tr.env_steps - tr.prefill) * tr.train_ratio / per_update
    if updates < 1:  # it would finish "trained" on the prefill's random actions alone
        raise RpwdError(f"the run would make no update: (train.env_steps {tr.env_steps} - train.prefill {tr.prefill}) x "
                        f"train.train_ratio {tr.train_ratio:g} / ({base_batch * k_plus_1} sequences a batch x "
                        f"train.seq_len {tr.seq_len}) = {updates:.2f}")
    # replay keeps one ring per env (Replay's streams) and samples whole sequences within one ring, so each ring
    # must hold one; else the first update fails seconds into the run, after its directory is made
    if tr.replay_capacity // tr.envs < tr.seq_len:
        raise RpwdError(f"train.replay_capacity {tr.replay_capacity} is {tr.replay_capacity // tr.envs} steps per env "
                        f"over train.envs {tr.envs}, fewer than one sequence of train.seq_len {tr.seq_len}")
    # train()'s credit reaches 1 in round r = ceil((prefill + per_update / ratio) / envs), when each ring holds
    # its reset frame and r steps (more only where an episode ended that soon)
    rounds = math.ceil((tr.prefill + per_update / tr.train_ratio) / tr.envs)
    if rounds + 1 < tr.seq_len:
        raise RpwdError(f"the first update would come after {rounds} steps of each env, before its replay holds one "
                        f"sequence of train.seq_len {tr.seq_len}: raise train.prefill to at least "
                        f"{tr.envs * (tr.seq_len - 1)} (train.envs x (train.seq_len - 1)), got {tr.prefill}")


def load_config(preset: str = "cpu", task: str = "lane", method: str = "dense",
                overrides: dict | list | tuple | None = None) -> Config:
    """Merge configs.yaml blocks defaults -> preset -> task -> the preset's own block for that task
    (presets.<preset>.tasks.<task>: a budget that belongs to one preset and one task) -> method -> that block's
    own block for the method (presets.<preset>.tasks.<task>.methods.<method>: e.g. the overtake teacher's levers,
    which hurt students), then overrides."""
    blocks = read_blocks()
    check_choice("preset", preset, blocks.get("presets", {}))
    check_choice("task", task, TASKS)
    check_choice("method", method, blocks.get("methods", {}))
    preset_block = dict(blocks["presets"][preset] or {})
    preset_tasks = preset_block.pop("tasks", None) or {}
    for name in preset_tasks:
        check_choice(f"presets.{preset}.tasks", name, TASKS)
    task_block = dict(preset_tasks.get(task) or {})
    task_methods = task_block.pop("methods", None) or {}
    for name in task_methods:
        check_choice(f"presets.{preset}.tasks.{task}.methods", name, blocks["methods"])
    data = merge(blocks.get("defaults", {}), preset_block)
    data = merge(data, (blocks.get("tasks") or {}).get(task) or {})
    data = merge(data, task_block)
    data = merge(data, {"method_cfg": dataclasses.asdict(METHODS[method])} if method in METHODS else {})
    data = merge(data, blocks["methods"][method] or {})
    data = merge(data, task_methods.get(method) or {})
    data = merge(data, {"preset": preset, "task": task, "method": method})
    data = merge(data, as_overrides(overrides))
    cfg = build_dataclass(Config, data)
    check_config(cfg)
    return cfg


BF16_CHOICES = ("auto", "true", "false")
DETER_NORMS = ("mean", "sum")
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")  # the CPU units that make bf16 matmuls faster than fp32


def cpuinfo(name: str) -> str:
    """The first `name : value` of Linux /proc/cpuinfo ("flags", "model name", "cpu family"...); "" elsewhere."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == name:
                return value.strip()
    except OSError:
        pass
    return ""


def cpu_flags() -> set[str]:
    """The CPU's feature flags (empty off Linux, which means fp32 under "auto")."""
    return set(cpuinfo("flags").split())


def use_bf16(setting: str, device: str = "cpu") -> bool:
    """Resolve train.bf16: "true"/"false" force it; "auto" asks the hardware."""
    check_choice("train.bf16", setting, BF16_CHOICES)
    if setting != "auto":
        return setting == "true"
    if device.startswith("cuda"):
        import torch
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return bool(cpu_flags() & set(BF16_CPU_FLAGS))


def precision_info(setting: str, device: str = "cpu") -> dict:
    """What argv.json and the bench record: the setting, what ran, and the flags that decided it."""
    return {"bf16_setting": setting, "bf16": use_bf16(setting, device),
            "cpu_bf16_flags": sorted(cpu_flags() & set(BF16_CPU_FLAGS)), "cpu_avx512": "avx512f" in cpu_flags()}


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


# Lane routes are 50-75 m of road: the authors' four CARLA lane spawns lie 47-75 m from their goals. At 150 m
# a uniformly random driver never reached a goal (0 of 300 episodes), so a sparse student never saw a reward.
LANE_ROUTE_M = (50.0, 75.0)  # driven length range of the lane routes
LEAD_IN, RUN_OUT = 10.0, 40.0  # road drawn before the spawn and after the goal
LANE_TRAIN_ROUTES, LANE_TEST_PER_KIND = 12, 3


def lane_routes(split: str, width: float) -> list[Route]:
    """train: 12 non-overlapping sub-routes (50-75 m) of one long winding reference road (seed 7), whose
    bends (radius 60-150 m) a random driver sometimes survives: about 4% of its episodes reach the goal.
    test: separately generated roads (seed 11) of three kinds, three each: multi-turn, single-turn, straight."""
    if split == "train":
        rng = np.random.default_rng(7)
        lengths = rng.uniform(*LANE_ROUTE_M, LANE_TRAIN_ROUTES)
        ref = _winding_pieces(rng, float(lengths.sum()) + LANE_TRAIN_ROUTES * RUN_OUT + LEAD_IN,
                              straight=(15, 40), radius=(60, 150), angle=(20, 50))
        routes, s0 = [], LEAD_IN
        for i, length in enumerate(lengths):  # consecutive pieces, each followed by a gap of RUN_OUT m
            piece = _cut(ref, s0 - LEAD_IN, s0 + length + RUN_OUT)
            routes.append(build_route(f"lane-train-{i}", "reference", piece, 1, width, LEAD_IN, LEAD_IN + length))
            s0 += length + RUN_OUT
        return routes
    rng = np.random.default_rng(11)
    routes = []
    for i in range(LANE_TEST_PER_KIND):
        length = rng.uniform(*LANE_ROUTE_M)
        total = LEAD_IN + length + RUN_OUT
        multi = _winding_pieces(rng, total, straight=(5, 15), radius=(25, 50), angle=(40, 80))
        routes.append(build_route(f"lane-test-multi-{i}", "multi-turn", _cut(multi, 0, total), 1, width, LEAD_IN,
                                  LEAD_IN + length))
    for i in range(LANE_TEST_PER_KIND):
        length = rng.uniform(*LANE_ROUTE_M)
        total = LEAD_IN + length + RUN_OUT
        r, a = rng.uniform(30, 45), math.radians(rng.uniform(60, 90))
        pre = rng.uniform(5, 15)
        arc = min(r * a, length - pre - 5)
        sign = 1.0 if i % 2 == 0 else -1.0
        pieces = [(pre + LEAD_IN, 0.0), (arc, sign * r), (total - pre - LEAD_IN - arc, 0.0)]
        routes.append(build_route(f"lane-test-single-{i}", "single-turn", pieces, 1, width, LEAD_IN, LEAD_IN + length))
    for i in range(LANE_TEST_PER_KIND):
        length = rng.uniform(*LANE_ROUTE_M)
        routes.append(build_route(f"lane-test-straight-{i}", "straight", [(LEAD_IN + length + RUN_OUT, 0.0)], 1, width,
                                  LEAD_IN, LEAD_IN + length))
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


def check_route(route, n: int, task: str, split: str) -> int:
    if not isinstance(route, (int, np.integer)) or not 0 <= route < n:
        raise RpwdError(f"route {route} is not one of {task} {split}'s {n} routes (0-{n - 1})")
    return int(route)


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
    # passing window: from ot_early_dist behind the lead to ot_overtake_ahead past it (authors': 10 m and 8 m)
    gap = st["lead_gap"]
    passing = -cfg.ot_overtake_ahead < gap < cfg.ot_early_dist and not st["overtaken"]
    past = gap <= -cfg.ot_overtake_ahead or st["overtaken"]
    dl = abs(st["spawn_offset"] - cfg.lane_width) if passing else dy  # |dy| from the lane to keep
    if passing and not cfg.ot_pass_lane:
        stay = 0.0  # beside the lead: free
    else:  # +-c / (0.5 + |dy|) around the lane to keep: the spawn lane, or in the window the passing lane
        stay = cfg.ot_stay / (0.5 + dl) if dl < cfg.lane_width / 2 else -cfg.ot_stay
    # a pull into that lane proportional to the offset: past the window only, or with ot_pass_lane everywhere
    centre = -(cfg.ot_return if past else cfg.ot_centre) * min(dl, cfg.lane_width) if past or cfg.ot_pass_lane else 0.0
    return {
        "progress": cfg.ot_progress * st["ds"],
        "speed": (v - abs(st["v_par"] - v) - 2 * abs(st["v_perp"])) * cfg.ot_speed_scale,
        **low_speed_terms(st["speed"], st["stalled_s"], cfg),
        "collision": -cfg.ot_collision * st["collision"],
        "off_band": -cfg.ot_off_band * st["off_band"],
        "ttc": -cfg.ot_ttc * max(0.0, 1.0 - st["ttc"] / cfg.ot_ttc_seconds),
        "lane_discipline": stay,
        "lane_centre": centre,
        "time": -cfg.ot_time,
        "exceed": cfg.ot_exceed * st["exceed_new"],
        "overtake": cfg.ot_overtake * (st["return_gain"] if cfg.ot_overtake_spread else st["overtaken_new"]),
        "goal": cfg.ot_goal * (st["success"] and st["overtaken"]),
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
N_ACTIONS = len(THROTTLES) * len(STEERS)  # a = throttle_index * len(STEERS) + steer_index


def action_to_controls(a: int) -> tuple[float, float]:
    """a = throttle index * len(STEERS) + steer index (authors' layout)."""
    return THROTTLES[a // len(STEERS)], STEERS[a % len(STEERS)]


def controls_to_action(throttle_idx: int, steer_idx: int) -> int:
    return throttle_idx * len(STEERS) + steer_idx


class Ego(Vehicle):
    """highway-env's bicycle model; the route tracks the lane, so skip the all-lanes search."""

    def on_state_update(self) -> None:
        pass


def success_rule(task: str, cfg: EnvConfig) -> str:
    """The success test DrivingEnv.step applies, in words, so an eval.json says which rule made its numbers
    (overtake success changed from 2 m of the goal to the goal line on 2026-12-18)."""
    if task == "lane":
        return f"within {cfg.success_radius:g} m of the route end, no collision"
    rule = f"the goal line across the band in either lane, or {cfg.success_radius:g} m of the goal, no collision"
    return rule + (", the overtake complete" if cfg.ot_success_needs_overtake else "")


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
        for key in (k for k in CONFIG_BOUNDS if k.startswith("env.")):  # make_env(bev_size=0) is not a ZeroDivisionError
            check_bound(key, getattr(cfg, key[len("env."):]))
        self.render_mode = render_mode
        self.routes = make_routes(task, split, cfg.lane_width)
        # each task's view (side in metres, fraction behind the ego), chosen once here
        metres, self.view_behind = ((cfg.bev_metres, cfg.bev_behind) if task == "lane"
                                    else (cfg.ot_bev_metres, cfg.ot_bev_behind))
        mpp = metres / cfg.bev_size
        self.rasters = [Raster(r, mpp, cfg.marking_width, cfg.lane_width) for r in self.routes]
        n = cfg.bev_size
        self.observation_space = spaces.Dict({
            "bev": spaces.Box(0, 255, (3, n, n), np.uint8),
            "flags": spaces.Box(0.0, 1.0, (2,), np.float32),
            "goal": spaces.Box(-1e4, 1e4, (2,), np.float32),  # metres; routes are far shorter
        })
        self.action_space = spaces.Discrete(N_ACTIONS)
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
        if "route" in options:  # an index past the split's routes is refused, not wrapped onto another route
            self.route_index = check_route(options["route"], len(self.routes), self.task, self.split)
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
        self.back_best, self.back_paid = None, 0.0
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
            raise RpwdError(f"action {action!r} is not in Discrete({N_ACTIONS})")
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
        # passed, ot_overtake_ahead m past the lead, not yet back: the overtake counts once within ot_overtake_centre
        coming_back = (route.lead is not None and self.exceeded and not self.overtaken
                       and st["lead_gap"] <= -cfg.ot_overtake_ahead)
        overtaken_new = coming_back and abs(y) <= cfg.ot_overtake_centre
        # the way back, as a fraction of one lane change (ot_overtake_spread pays it): metres newly gained toward
        # ot_overtake_centre, never the same ground twice; the overtake's step gets the rest
        return_gain = 0.0
        if coming_back:
            span = cfg.lane_width - cfg.ot_overtake_centre
            to_go = min(max(abs(y) - cfg.ot_overtake_centre, 0.0), span)
            self.back_best = to_go if self.back_best is None else self.back_best  # the window just closed
            return_gain = 1.0 - self.back_paid if overtaken_new else max(self.back_best - to_go, 0.0) / span
            self.back_best, self.back_paid = min(self.back_best, to_go), self.back_paid + return_gain
        self.overtaken |= overtaken_new
        st.update(exceed=self.exceeded, overtaken=self.overtaken, exceed_new=exceed_new,
                  overtaken_new=overtaken_new, return_gain=return_gain)
        # termination (paper Sec. term-criteria)
        near_goal = np.linalg.norm(self.ego.position - self.goal_xy) < cfg.success_radius
        in_band = route.lead is None or -cfg.ot_band_right <= y <= cfg.lane_width + cfg.ot_band_left
        # overtake: the goal region is the goal line across the band, in either lane (the authors' sparse env pays
        # the ego past the line or within 2 m of the goal; the spec: "crossing the terminal line"); lane: 2 m of the
        # goal, which a car still inside its 4 m lane is when it crosses the line
        reached = near_goal or (route.lead is not None and s >= route.s_goal and in_band)
        success = reached and not collision and (route.lead is None or self.overtaken
                                                 or not cfg.ot_success_needs_overtake)
        self.stalled_s = self.stalled_s + self.dt if st["speed"] < cfg.stall_kmh / 3.6 else 0.0
        st["stalled_s"] = self.stalled_s
        reason = ("success" if success else "collision" if collision
                  else "stall" if self.stalled_s > cfg.stall_seconds
                  else "off_band" if not in_band
                  else "past_goal" if s > route.s_goal + cfg.success_radius
                  else "")
        st.update(success=success, off_band=reason == "off_band")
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
            st["lead_gap"] = gap = self._lead_gap()
            # time to bumper contact behind the lead, if the two overlap side to side (centres within a car
            # width) and the ego closes on it
            closing = v_par - self.route.lead["speed"]
            behind = gap > 0 and abs(d - self.lead_d) < Vehicle.WIDTH and closing > 0
            st["ttc"] = max(gap - Vehicle.LENGTH, 0.0) / closing if behind else math.inf
        return st

    def _obs(self, st: dict) -> dict:
        cfg = self.cfg
        cls_map, frame = self.raster.view(self.ego.position, self.ego.heading, cfg.bev_size, self.view_behind)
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
                success_radius: float = 2.0, success_reward: float = 1.0, collision_penalty: float = 0.0,
                min_goal_dist: float = 0.0, mask_after_success: bool = True) -> list[dict]:
    """Return [seq, copy_1, ..., copy_k]. Each copy takes one desired goal g = achieved_goal[t'] with t'
    strictly after a random step t0 of the same episode and at most `horizon` steps later (None: any
    later step, the authors' variant). Reward is recomputed by the sparse success test (|achieved - g| <
    radius); the first relabelled success is terminal and `mask` is 0 after it and outside g's episode.
    min_goal_dist > 0 draws g only among later steps at least that far from achieved_goal[t0]; when the window
    holds none (a car that crawls or stands still), the copy is masked out whole (`her_used` False) rather than
    given a near goal, so the knob really removes goals nearer than that. Each copy's `her_free` says whether its
    success came for free: g within the success radius of where the car already was at t0 (a car standing still
    meets every such goal at once). mask_after_success False keeps the steps after the relabelled success (the
    released code): their reward stays 0 but for the collision penalty, and the episode's own terminals stay.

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
        used = True
        if min_goal_dist > 0:
            far = np.linalg.norm(achieved[t0 + 1:hi + 1] - achieved[t0], axis=-1)
            ok = np.flatnonzero(far >= min_goal_dist)
            used = len(ok) > 0
            tg = t0 + 1 + int(rng.choice(ok)) if used else t0
        g = achieved[tg]
        hit = same & (np.linalg.norm(achieved - g, axis=-1) < success_radius) & ~seq["is_first"].astype(bool)
        t_s = int(np.flatnonzero(hit)[0]) if hit.any() else tg
        copy = dict(seq)
        copy["desired_goal"] = np.broadcast_to(g, achieved.shape).astype(np.asarray(seq["desired_goal"]).dtype)
        kept = same & ((t_idx <= t_s) | (not mask_after_success))  # the steps of the copy a loss sees
        reward = np.zeros(T, np.asarray(seq["reward"]).dtype)
        reward[t_s] = success_reward
        if collision_penalty and "flags" in seq:
            reward -= collision_penalty * np.asarray(seq["flags"])[:, 0] * kept
        copy["reward"] = reward
        terminal = (np.asarray(seq["is_terminal"]) * (t_idx > t_s) * (not mask_after_success)).astype(
            np.asarray(seq["is_terminal"]).dtype)  # the episode's own end, where the copy still shows it
        terminal[t_s] = 1
        copy["is_terminal"] = terminal
        if "is_last" in seq:
            copy["is_last"] = terminal.copy()
        copy["mask"] = (np.asarray(seq["mask"]) * (kept & used)).astype(np.asarray(seq["mask"]).dtype)
        if "goal" in seq:
            copy["goal"] = goal_obs(g, achieved, np.asarray(seq["heading"]))
        copy["her_free"] = bool(used and np.linalg.norm(achieved[t0] - g) < success_radius)
        copy["her_used"], copy["her_t0"] = used, t0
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


def scripted_follow_action(info: dict, keep: float = 12.0) -> int:
    """Stay in the spawn lane behind the lead: lane keeping, throttle only while more than `keep` m behind."""
    lane = scripted_lane_action(info, offset=info["spawn_offset"])
    return lane if info["lead_gap"] > keep else controls_to_action(0, lane % len(STEERS))


def overtake_drivers(lane_width: float = 4.0) -> dict:
    """Named scripted behaviours on the overtake task, each a policy(obs, info), for auditing the dense
    reward (reward_audit): a teacher learns whichever of them the discounted reward ranks first."""
    return {
        "full": lambda o, i: scripted_overtake_action(i, lane_width),  # pass and return 8 m ahead
        "pass_and_stay": lambda o, i: scripted_overtake_action(i, lane_width, pull_in=1e9),
        # on the lane marking the whole route: squeezes past the swinging lead without a lane change (a
        # teacher found this at the pull of 2 per metre)
        "straddle": lambda o, i: scripted_lane_action(i, offset=i["spawn_offset"] - lane_width / 2),
        "follow": lambda o, i: scripted_follow_action(i, keep=18.0),  # behind the lead, outside the window
        "ram": lambda o, i: scripted_overtake_action(i, lane_width, pull_out=-1e9),  # cruise into its back
        "stand_still": lambda o, i: controls_to_action(0, STEERS.index(0.0)),
    }


def scripted_action(task: str, info: dict, lane_width: float = 4.0) -> int:
    return scripted_lane_action(info) if task == "lane" else scripted_overtake_action(info, lane_width)


def run_episode(env: DrivingEnv, policy, route: int | None = None, seed: int | None = None, frames: bool = False) -> dict:
    """Roll one episode; policy(obs, info) -> action. Returns the info trace and (optionally) frames."""
    obs, info = env.reset(seed=seed, options=None if route is None else {"route": route})
    infos, seen, actions, total = [info], [obs] if frames else [], [], 0.0
    done = False
    while not done:
        a = policy(obs, info)
        obs, r, term, trunc, info = env.step(a)
        total += r
        infos.append(info)
        actions.append(a)
        if frames:
            seen.append(obs)
        done = term or trunc
    return {"infos": infos, "obs": seen, "frames": [o["bev"] for o in seen], "actions": actions, "return": total,
            "success": bool(infos[-1]["success"]), "termination": infos[-1]["termination"]}


# =====================================================================================================
# Replay: a ring of steps; sequences of seq_len consecutive steps that may cross episode boundaries
# (the RSSM resets its state where is_first is set, as DreamerV3 does). Uniform or prioritised.
# Step t stores obs_t with the action that led to it, the reward received on arriving, is_first and
# is_terminal of obs_t, and the privileged goals HER needs.
# =====================================================================================================


class Replay:
    """`streams` rings side by side, one per environment, so a sequence never mixes two envs' steps.
    Stream k owns slots [k * C, (k + 1) * C) with C = capacity // streams."""

    def __init__(self, capacity: int, bev_shape: tuple, seed: int, prioritized: bool = False,
                 alpha: float = 0.7, beta: float = 0.7, streams: int = 1):
        self.streams, self.cap = streams, capacity // streams
        self.capacity, self.prioritized, self.alpha, self.beta = self.cap * streams, prioritized, alpha, beta
        n = self.capacity
        self.data = {
            "bev": np.zeros((n, *bev_shape), np.uint8),  # images as uint8: 12 KB a step at 64x64
            "flags": np.zeros((n, 2), np.float32), "goal": np.zeros((n, 2), np.float32),
            "action": np.zeros(n, np.int64), "reward": np.zeros(n, np.float32),
            "is_first": np.zeros(n, bool), "is_terminal": np.zeros(n, bool),
            "achieved_goal": np.zeros((n, 2), np.float32), "desired_goal": np.zeros((n, 2), np.float32),
            "heading": np.zeros(n, np.float32),
        }
        self.priority = np.zeros(n, np.float64)  # per sequence start
        self.sizes, self.heads = np.zeros(streams, np.int64), np.zeros(streams, np.int64)
        self.max_priority = 1.0
        self.rng = np.random.default_rng(seed)

    @property
    def size(self) -> int:
        return int(self.sizes.sum())

    def add(self, step: dict, stream: int = 0) -> None:
        i = stream * self.cap + self.heads[stream]
        for k, v in step.items():
            self.data[k][i] = v
        self.priority[i] = self.max_priority
        self.heads[stream] = (self.heads[stream] + 1) % self.cap
        self.sizes[stream] = min(self.sizes[stream] + 1, self.cap)

    def add_step(self, obs: dict, info: dict, action: int = 0, reward: float = 0.0, first: bool = False,
                 terminal: bool = False, stream: int = 0) -> None:
        """Store obs_t with the action that led to it and the reward received on arriving."""
        self.add({"bev": obs["bev"], "flags": obs["flags"], "goal": obs["goal"], "action": action, "reward": reward,
                  "is_first": first, "is_terminal": terminal, "achieved_goal": info["achieved_goal"],
                  "desired_goal": info["desired_goal"], "heading": info["heading"]}, stream)

    def fill(self) -> None:
        """Mark every slot written (the bench tiles real frames over the whole ring first)."""
        self.sizes[:], self.heads[:] = self.cap, 0

    def _valid_starts(self, T: int) -> np.ndarray:
        """Global slots whose T steps are all written and do not run across their stream's write head."""
        out = []
        for k in range(self.streams):
            n, head = int(self.sizes[k]), int(self.heads[k])
            local = np.arange(max(0, n - T + 1)) if n < self.cap else (np.arange(self.cap - T + 1) + head) % self.cap
            out.append(k * self.cap + local)
        return np.concatenate(out)

    def _window(self, s: np.ndarray, T: int) -> np.ndarray:
        """Global slots (len(s), T) of the sequences starting at global slots s, wrapping within a stream."""
        base, local = (s // self.cap) * self.cap, s % self.cap
        return base[:, None] + (local[:, None] + np.arange(T)) % self.cap

    def sample(self, batch: int, T: int, terminal_frac: float = 0.0, reward_frac: float = 0.0,
               head_weights: bool = False) -> tuple[dict, np.ndarray, np.ndarray]:
        """(B, T) batch, its start slots and importance weights. terminal_frac: that fraction of the B sequences
        is drawn uniformly among those that hold an episode's terminal step (a collision, the goal), under 1% of
        the steps uniform replay shows the world model; reward_frac: that fraction among those holding a step
        with a nonzero reward (for a sparse reward: the goal and the crashes, not the exits and stalls that make
        most terminal steps; for a dense reward nearly every sequence). Their importance weights are 1; an
        event the replay does not hold yet leaves its share to uniform replay. head_weights: seq["head_w"] (B, T)
        holds each sequence's u / q, its probability under uniform replay over its probability under this draw,
        so a loss weighted by it has uniform replay's expectation (train.unbias_heads)."""
        starts = self._valid_starts(T)
        if len(starts) == 0:
            raise RpwdError(f"replay holds {self.size} steps, fewer than one sequence of {T}")
        pools = []  # (starts holding the event, how many to draw), drawn after the uniform part
        for frac, key in ((terminal_frac, "is_terminal"), (reward_frac, "reward")):
            n = int(round(batch * frac))
            pool = starts[(self.data[key][self._window(starts, T)] != 0).any(1)] if n else starts[:0]
            if len(pool):
                pools.append((pool, n))
        n_uniform = batch - sum(n for _, n in pools)
        if self.prioritized:
            p = self.priority[starts] ** self.alpha
            p /= p.sum()
            pick = self.rng.choice(len(starts), n_uniform, p=p)
            weights = (len(starts) * p[pick]) ** -self.beta
            weights /= weights.max()
        else:
            pick = self.rng.integers(len(starts), size=n_uniform)
            weights = np.ones(n_uniform)
        s = starts[pick]
        for pool, n in pools:
            s = np.concatenate([s, pool[self.rng.integers(len(pool), size=n)]])
            weights = np.concatenate([weights, np.ones(n)])
        idx = self._window(s, T)  # (B, T)
        seq = {k: v[idx] for k, v in self.data.items()}
        seq["is_first"][:, 0] = True  # a sequence starts from the learned initial state
        seq["mask"] = np.ones(idx.shape, np.float32)
        if head_weights:  # N q(s) = share_uniform + sum_e share_e [s in pool_e] N / N_e
            nq = np.full(len(s), n_uniform / batch)
            for pool, n in pools:
                nq += n / batch * np.isin(s, pool) * len(starts) / len(pool)
            seq["head_w"] = np.repeat((1.0 / nq)[:, None], T, 1).astype(np.float32)
        return seq, s, weights.astype(np.float32)

    def update_priorities(self, starts: np.ndarray, losses: np.ndarray) -> None:
        if self.prioritized:
            self.priority[starts] = np.maximum(losses, 1e-6)
            self.max_priority = max(self.max_priority, float(np.max(losses)))

    def _order(self) -> np.ndarray:
        """Written slots, stream by stream, oldest first."""
        return np.concatenate([k * self.cap + (np.arange(n) + (self.heads[k] if n == self.cap else 0)) % self.cap
                               for k, n in enumerate(self.sizes.tolist())])

    def state_dict(self) -> dict:
        import torch
        order = self._order()
        return {"sizes": torch.from_numpy(self.sizes.copy()), "priority": torch.from_numpy(self.priority[order].copy()),
                "max_priority": self.max_priority,
                **{f"data.{k}": torch.from_numpy(v[order].copy()) for k, v in self.data.items()},
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, sd: dict) -> None:
        sizes = sd["sizes"].numpy() if "sizes" in sd else np.array([int(sd["size"])])
        if len(sizes) != self.streams or (sizes > self.cap).any():
            raise RpwdError(f"checkpoint replay has {len(sizes)} streams of up to {sizes.max()} steps; this run has "
                            f"{self.streams} of {self.cap} (train.envs and train.replay_capacity must match)")
        off = 0
        for k, n in enumerate(sizes.tolist()):
            sl = slice(k * self.cap, k * self.cap + n)
            for key in self.data:
                self.data[key][sl] = sd[f"data.{key}"][off:off + n].numpy()
            self.priority[sl] = sd["priority"][off:off + n].numpy()
            off += n
        self.sizes[:] = sizes
        self.heads[:] = sizes % self.cap
        self.max_priority = float(sd.get("max_priority", self.priority.max(initial=1.0)))
        self.rng.bit_generator.state = sd["rng"]


def her_batch(seq: dict, k: int, horizon: int | None, rng, env_cfg: EnvConfig,
              min_goal_dist: float = 0.0, mask_after_success: bool = True) -> tuple[dict, float, float]:
    """(B, T) batch -> (B * (k + 1), T): every sequence followed by its k relabelled copies. Rewards stay
    in env units, like the replay's (the loss applies train.reward_scale). Also returns the fraction of the
    copies used (not masked out by min_goal_dist) and, of those, the fraction whose success came for free
    (her_relabel's `her_used` and `her_free`)."""
    rows = []
    for b in range(len(seq["reward"])):
        one = {key: v[b] for key, v in seq.items()}
        one["is_terminal"] = one["is_terminal"].astype(np.float32)
        rows += her_relabel(one, k=k, horizon=horizon, rng=rng, success_radius=env_cfg.success_radius,
                            success_reward=env_cfg.success_reward, collision_penalty=env_cfg.collision_penalty,
                            min_goal_dist=min_goal_dist, mask_after_success=mask_after_success)
    copies = [r for r in rows if "her_used" in r]
    free = [r["her_free"] for r in copies if r["her_used"]]
    return ({key: np.stack([np.asarray(r[key]) for r in rows]) for key in seq},
            float(np.mean([r["her_used"] for r in copies])) if copies else 0.0, float(np.mean(free)) if free else 0.0)


def batch_events(seq: dict) -> dict:
    """What one (B, T) batch shows the world model: the steps its losses see (mask > 0) and, per 1 000 of them,
    crashes (the collision flag) and successes (a terminal step with a positive reward). HER's copies end at
    their relabelled success, so they add successes and, with her.mask_after_success, no crash."""
    seen = np.asarray(seq["mask"]) > 0
    crash = (np.asarray(seq["flags"])[..., 0] > 0) & seen
    success = (np.asarray(seq["is_terminal"]) > 0) & (np.asarray(seq["reward"]) > 0) & seen & ~crash
    n = int(seen.sum())
    return {"batch/steps": float(n), "batch/crashes_per_1k": 1e3 * crash.sum() / max(n, 1),
            "batch/successes_per_1k": 1e3 * success.sum() / max(n, 1)}


# =====================================================================================================
# Networks: CNN encoder/decoder, RSSM (GRU deter + categorical stoch), reward/continuation heads,
# actor and critic. SiLU + LayerNorm everywhere; symlog on vector inputs; symlog two-hot outputs.
# =====================================================================================================

import torch  # noqa: E402  (kept here so the env half above stays torch-free to copy)
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402


def symlog(x):
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x):
    return torch.sign(x) * torch.expm1(x.abs())


class TwoHot:
    """Two-hot over `bins` bins for the reward and critic heads (DreamerV3). space "symlog" (the 2023 paper, the
    authors' agent): bins equally spaced in [-20, 20] of symlog space, two-hot in that space, and the
    prediction symexp of the mean bin position. "symexp" (DreamerV3's later heads): the same bins mapped to
    real values by symexp, two-hot between real values, and the prediction the probability-weighted mean of
    the bins. The two differ on a head that is unsure: 1% of the mass on +200 predicts 0.05 in symlog space
    (symexp(0.01 * symlog 200)) and 2.0 in symexp space, so only the latter carries a rare sparse reward into
    imagination at its expected size."""

    def __init__(self, bins: int = 255, device="cpu", space: str = "symlog"):
        check_choice("model.twohot", space, TWOHOT_SPACES)
        self.space = space
        if space == "symlog":
            self.bins = torch.linspace(-20.0, 20.0, bins, device=device)
        else:  # a grid mirrored exactly about 0 (with 0 itself for odd bins), so a uniform head predicts 0
            half = symexp(torch.linspace(-20.0, 0.0, (bins + 1) // 2, device=device))
            self.bins = torch.cat([half, -half[:-1].flip(0)] if bins % 2 else [half, -half.flip(0)])

    def encode(self, y: torch.Tensor) -> torch.Tensor:
        x = (symlog(y) if self.space == "symlog" else y).clamp(self.bins[0], self.bins[-1])
        hi = torch.bucketize(x, self.bins).clamp(1, len(self.bins) - 1)  # bins[hi-1] <= x <= bins[hi]
        lo = hi - 1
        w_hi = (x - self.bins[lo]) / (self.bins[hi] - self.bins[lo])
        out = torch.zeros(*x.shape, len(self.bins), device=x.device)
        out.scatter_(-1, lo.unsqueeze(-1), (1 - w_hi).unsqueeze(-1))
        out.scatter_add_(-1, hi.unsqueeze(-1), w_hi.unsqueeze(-1))
        return out

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        # float32: a bf16 softmax over 255 bins is off by 0.2-0.4% in the decoded value
        probs = logits.float().softmax(-1)
        if self.space == "symlog":
            return symexp((probs * self.bins).sum(-1))
        # pairs of bins summed from the middle out: a left-to-right sum of bins up to +-4.9e8 leaves a uniform
        # (zero-initialised) head far from 0 in float32, where the symmetric sum gives exactly 0
        n, m = len(self.bins), len(self.bins) // 2
        wb = probs * self.bins
        return (wb[..., :m].flip(-1) + wb[..., n - m:]).sum(-1) + (wb[..., m] if n % 2 else 0.0)

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the two-hot target under the predicted bins, per element (float32)."""
        return -(self.encode(target.float()) * logits.float().log_softmax(-1)).sum(-1)


def sample_index(probs: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
    """Categorical sample over the last axis by inverse CDF: one uniform per distribution (u, drawn here
    unless given), which is several times cheaper on the CPU than torch.multinomial's draws per class."""
    probs = probs.float()  # a bf16 cumsum near 1 has steps of 0.004: it never draws a 0.1% class past the argmax
    u = torch.rand(*probs.shape[:-1], 1, device=probs.device) if u is None else u
    return (probs.cumsum(-1) < u * probs.sum(-1, keepdim=True)).sum(-1).clamp(max=probs.shape[-1] - 1)


def mlp(inp: int, units: int, layers: int, out: int | None = None, zero_out: bool = False) -> nn.Sequential:
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, units, bias=False), nn.LayerNorm(units), nn.SiLU()]
        d = units
    if out is not None:
        head = nn.Linear(d, out)
        if zero_out:  # DreamerV3: zero-init reward and critic outputs so early predictions are 0
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        mods.append(head)
    return nn.Sequential(*mods)


def _conv_stack(size: int, depth: int) -> list[int]:
    """Channel widths of the stride-2 stack from `size` down to 4x4: depth, 2 depth, ... (at most 8x)."""
    chans, res, d = [], size, depth
    while res > 4:
        chans.append(d)
        d, res = min(2 * d, 8 * depth), res // 2
    return chans


class Encoder(nn.Module):
    def __init__(self, size: int, depth: int, vec_dim: int, vec_units: int):
        super().__init__()
        mods, c = [], 3
        for d in _conv_stack(size, depth):
            mods += [nn.Conv2d(c, d, 4, 2, 1, bias=False), nn.GroupNorm(1, d), nn.SiLU()]
            c = d
        self.cnn = nn.Sequential(*mods, nn.Flatten())
        self.vec = mlp(vec_dim, vec_units, 2)
        self.out_dim = c * 16 + vec_units

    def forward(self, img: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        """img: (N, 3, H, W) float in [-0.5, 0.5] (see image_input); vec: (N, 4) raw flags and goal."""
        return torch.cat([self.cnn(img), self.vec(symlog(vec))], -1)


def image_output(img: torch.Tensor) -> np.ndarray:
    """Decoder output (N, 3, H, W) in [-0.5, 0.5] -> (N, H, W, 3) uint8 frames; the inverse of image_input."""
    return ((img.clamp(-0.5, 0.5) + 0.5) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


def image_input(bev: torch.Tensor) -> torch.Tensor:
    """uint8 (N, 3, H, W) -> float in [-0.5, 0.5], channels-last (the encoder input and decoder target)."""
    return bev.to(torch.float32, memory_format=torch.channels_last).div_(255.0).sub_(0.5)


class Decoder(nn.Module):
    """feat -> image (N, 3, H, W) in [-0.5, 0.5] and symlog vector inputs."""

    def __init__(self, feat: int, size: int, depth: int, vec_dim: int, units: int):
        super().__init__()
        chans = _conv_stack(size, depth)[::-1]
        self.c0 = chans[0]
        self.fc = nn.Linear(feat, self.c0 * 16)
        mods = []
        for c_in, c_out in zip(chans, chans[1:] + [3]):
            mods.append(nn.ConvTranspose2d(c_in, c_out, 4, 2, 1, bias=c_out == 3))
            if c_out != 3:
                mods += [nn.GroupNorm(1, c_out), nn.SiLU()]
        self.deconv = nn.Sequential(*mods)
        self.vec = mlp(feat, units, 1, vec_dim)

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.fc(feat).view(-1, self.c0, 4, 4)
        return self.deconv(x), self.vec(feat)


class RSSM(nn.Module):
    """h_t = f(h_{t-1}, z_{t-1}, a_{t-1}) (GRU);  prior p(z_t | h_t);  posterior q(z_t | h_t, e_t)."""

    def __init__(self, deter: int, stoch: int, classes: int, hidden: int, actions: int, embed: int, unimix: float):
        super().__init__()
        self.deter, self.stoch, self.classes, self.actions, self.unimix = deter, stoch, classes, actions, unimix
        self.init_deter = nn.Parameter(torch.zeros(deter))  # learned initial state
        self.img_in = nn.Sequential(nn.Linear(stoch * classes + actions, hidden, bias=False), nn.LayerNorm(hidden), nn.SiLU())
        self.gru = nn.GRUCell(hidden, deter)
        self.prior_net = mlp(deter, hidden, 1, stoch * classes)
        self.post_net = mlp(deter + embed, hidden, 1, stoch * classes)

    def logits(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw (N, S*K) -> float32 log-probs (N, S, K) with `unimix` of uniform mixed in."""
        # float32 before the softmax: in bf16 the 1% unimix floor of a peaked latent rounds away
        probs = raw.float().view(*raw.shape[:-1], self.stoch, self.classes).softmax(-1)
        return torch.log((1 - self.unimix) * probs + self.unimix / self.classes)

    def sample(self, logits: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        """One-hot sample with straight-through gradients: (N, S, K); u (N, S, 1) fixes the uniforms."""
        probs = logits.exp()
        onehot = F.one_hot(sample_index(probs, u), self.classes).to(probs.dtype)
        return onehot + probs - probs.detach()

    def initial(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Learned h_0 = tanh(w) and z_0 = the one-hot mode of its prior (DreamerV3), float32."""
        deter = torch.tanh(self.init_deter).expand(n, -1)
        stoch = F.one_hot(self.logits(self.prior_net(deter)).argmax(-1), self.classes).float()
        return deter, stoch

    def deter_step(self, deter, stoch, action) -> torch.Tensor:
        """h_t = f(h_{t-1}, z_{t-1}, a_{t-1})."""
        return self.gru(self.img_in(torch.cat([stoch.flatten(-2), action], -1)), deter)

    def embed_proj(self, embed: torch.Tensor) -> torch.Tensor:
        """The embedding's share of the posterior net's first layer, (..., hidden): post_net(cat[h, e]) is
        W_h h + W_e e, and W_e e does not depend on the recurrence, so observe() makes it for all T steps in one
        matmul before its loop (the observe pass 28% faster forward and backward at the reference sizes, on the
        2-core AMD EPYC without bf16 units, fp32; the same values to 1e-6)."""
        return embed @ self.post_net[0].weight[:, self.deter:].t()

    def posterior(self, deter: torch.Tensor, e_proj: torch.Tensor) -> torch.Tensor:
        """(h_t, embed_proj(e_t)) -> posterior log-probs of z_t, q(z_t | h_t, e_t)."""
        x = torch.addmm(e_proj, deter, self.post_net[0].weight[:, :self.deter].t())
        return self.logits(self.post_net[1:](x))

    def img_step(self, deter, stoch, action) -> tuple[torch.Tensor, torch.Tensor]:
        """(h_{t-1}, z_{t-1}, a_{t-1}) -> (h_t, prior log-probs of z_t)."""
        deter = self.deter_step(deter, stoch, action)
        return deter, self.logits(self.prior_net(deter))

    def observe(self, embed, action, is_first, prior_deter: bool = False) -> dict:
        """Filter a (B, T) batch. action[:, t] is a_{t-1} (one-hot), zero where is_first.
        Returns per step: deter (B, T, D), stoch (B, T, S, K), post and prior log-probs (B, T, S, K),
        and with prior_deter=True the one-step open-loop deter f(h_{t-1}, mode(prior_{t-1}), a_{t-1}),
        the prior path's deterministic state, which the distillation loss aligns.
        Only h_t and the posterior sample must run step by step; the prior and the open-loop deter depend
        on the h sequence alone, so they run batched over all B * T steps after the loop: T small MLP calls
        become one. The loop itself skips the restart masking at steps where no sequence restarts, and takes the
        embedding's share of the posterior layer from one matmul made before it (embed_proj); the test
        test_observe_is_the_step_by_step_filter holds all of it to the plain step-by-step filter."""
        B, T = embed.shape[:2]
        init_d, init_s = self.initial(B)
        deter, stoch = init_d, init_s
        first = is_first.float().unsqueeze(-1)  # (B, T, 1)
        starts = is_first.any(0).tolist()  # steps where some sequence restarts; the others skip the masking
        e_proj = self.embed_proj(embed)  # (B, T, hidden)
        out = {k: [] for k in ("deter", "stoch", "post")}
        for t in range(T):
            act = action[:, t]
            if starts[t]:
                keep = 1 - first[:, t]
                deter = keep * deter + first[:, t] * init_d
                stoch = keep.unsqueeze(-1) * stoch + first[:, t].unsqueeze(-1) * init_s
                act = act * keep
            deter = self.deter_step(deter, stoch, act)
            post = self.posterior(deter, e_proj[:, t])
            stoch = self.sample(post)
            for k, v in (("deter", deter), ("stoch", stoch), ("post", post)):
                out[k].append(v)
        res = {k: torch.stack(v, 1) for k, v in out.items()}
        res["prior"] = self.logits(self.prior_net(res["deter"]))  # p(z_t | h_t), (B, T, S, K)
        if not prior_deter:
            res["prior_deter"] = res["deter"]
            return res
        # h_{t-1} and mode(p(z_{t-1} | h_{t-1})), restarted from the initial state where an episode begins
        d_prev = torch.cat([init_d.unsqueeze(1), res["deter"][:, :-1]], 1)
        z_prev = F.one_hot(res["prior"][:, :-1].argmax(-1), self.classes).float()
        z_prev = torch.cat([init_s.unsqueeze(1), z_prev], 1)
        d_prev = (1 - first) * d_prev + first * init_d.unsqueeze(1)
        z_prev = (1 - first).unsqueeze(-1) * z_prev + first.unsqueeze(-1) * init_s.unsqueeze(1)
        d_open = self.deter_step(d_prev.flatten(0, 1), z_prev.flatten(0, 1), (action * (1 - first)).flatten(0, 1))
        res["prior_deter"] = torch.where(first.bool(), init_d.unsqueeze(1), d_open.view(B, T, -1))
        return res


def feat_of(deter: torch.Tensor, stoch: torch.Tensor) -> torch.Tensor:
    return torch.cat([deter, stoch.flatten(-2)], -1)


class WorldModel(nn.Module):
    def __init__(self, cfg: Config, actions: int = N_ACTIONS, vec_dim: int = 4):
        super().__init__()
        m, size = cfg.model, cfg.env.bev_size
        self.encoder = Encoder(size, m.cnn_depth, vec_dim, m.vec_units)
        self.rssm = RSSM(m.deter, m.stoch, m.classes, m.hidden, actions, self.encoder.out_dim, m.unimix)
        feat = m.deter + m.stoch * m.classes
        self.decoder = Decoder(feat, size, m.cnn_depth, vec_dim, m.units)
        self.reward = mlp(feat, m.units, m.layers, m.bins, zero_out=True)
        self.cont = mlp(feat, m.units, m.layers, 1)
        self.feat_dim, self.actions = feat, actions


class Actor(nn.Module):
    def __init__(self, feat: int, units: int, layers: int, actions: int, unimix: float):
        super().__init__()
        self.net, self.unimix, self.actions = mlp(feat, units, layers, actions), unimix, actions

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """float32 log-probs over the 10 actions with `unimix` uniform mixed in."""
        # float32 before the softmax: in bf16 a p = 0.99 actor loses the unimix floor past its argmax
        probs = self.net(feat).float().softmax(-1)
        return torch.log((1 - self.unimix) * probs + self.unimix / self.actions)


def latent_shapes(cfg: Config) -> dict:
    return {"deter": cfg.model.deter, "stoch": cfg.model.stoch, "classes": cfg.model.classes,
            "bev_size": cfg.env.bev_size}


# =====================================================================================================
# Losses: pure functions of tensors, so each can be tested alone.
# =====================================================================================================


def categorical_kl(p_logits: torch.Tensor, q_logits: torch.Tensor) -> torch.Tensor:
    """KL(p || q) of S independent categoricals given log-probs (..., S, K) -> (...,) summed over S."""
    return (p_logits.exp() * (p_logits - q_logits)).sum(-1).sum(-1)


def kl_losses(post: torch.Tensor, prior: torch.Tensor, free_nats: float) -> tuple[torch.Tensor, torch.Tensor]:
    """DreamerV3 KL balancing with free bits: dyn trains the prior, rep the posterior, each >= free."""
    dyn = categorical_kl(post.detach(), prior).clamp(min=free_nats)
    rep = categorical_kl(post, prior.detach()).clamp(min=free_nats)
    return dyn, rep


def lambda_return(reward: torch.Tensor, disc: torch.Tensor, value: torch.Tensor, lam) -> torch.Tensor:
    """R_t = r_{t+1} + d_{t+1} ((1 - lam) v_{t+1} + lam R_{t+1}),  R_H = v_H.
    reward, disc: (H, N) for steps 1..H; value: (H + 1, N) for steps 0..H -> returns (H, N) for 0..H-1.
    lam: a float, or (H, N) per step (0 where the return must stop at v_{t+1}: an episode's last step)."""
    H = reward.shape[0]
    ret, out = value[-1], []
    for t in reversed(range(H)):
        lam_t = lam[t] if torch.is_tensor(lam) else lam
        ret = reward[t] + disc[t] * ((1 - lam_t) * value[t + 1] + lam_t * ret)
        out.append(ret)
    return torch.stack(out[::-1])


def replay_returns(reward: torch.Tensor, is_terminal: torch.Tensor, is_first: torch.Tensor, boot: torch.Tensor,
                   gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Lambda-returns along (B, T) replay sequences (DreamerV3's replay value targets): the real reward
    r_{t+1} that came on arriving at t+1, bootstrapped with boot (B, T), the imagined return from each state.
    A sequence may hold the end of one episode and the start of the next: the return from t stops at an
    episode's last step (terminal: nothing after it; cut by the time limit: its boot). Returns the targets
    (B, T - 1) for steps 0..T-2 and their weight (B, T - 1): 0 on an episode's last step, whose successor
    belongs to another episode (a terminal state's value is 0 by definition and is never bootstrapped)."""
    term = is_terminal.float()
    last = torch.maximum(torch.cat([is_first[:, 1:].float(), torch.zeros_like(term[:, :1])], 1), term)  # t + 1 starts anew
    disc = gamma * (1 - term[:, 1:])  # d_{t+1}: no reward after a terminal
    ret = lambda_return(reward[:, 1:].T, disc.T, boot.T, lam * (1 - last[:, 1:]).T)  # (T - 1, B)
    return ret.T.contiguous(), 1 - last[:, :-1]


def distill_losses(student: dict, teacher: dict, mask: torch.Tensor, deter_norm: str = "mean") -> dict:
    """Latent alignment of the student to a frozen teacher on the same batch, each term a masked mean:
    post_deter = MSE(h^S, h^T); post_stoch = KL(q^T || q^S); prior_deter = MSE of the open-loop deter;
    prior_stoch = KL(p^T || p^S). deter_norm: the deter terms' mean ("mean", an MSE) or sum ("sum") over the
    deter's elements (see DistillConfig). The teacher side is detached, so gradients reach only the student."""
    t = {k: v.detach() for k, v in teacher.items()}
    sq = lambda a, b: (a - b).square().mean(-1) if deter_norm == "mean" else (a - b).square().sum(-1)
    per_step = {
        "post_deter": sq(student["deter"], t["deter"]),
        "post_stoch": categorical_kl(t["post"], student["post"]),
        "prior_deter": sq(student["prior_deter"], t["prior_deter"]),
        "prior_stoch": categorical_kl(t["prior"], student["prior"]),
    }
    denom = mask.sum().clamp(min=1)
    return {k: (v * mask).sum() / denom for k, v in per_step.items()}


def huber(x: torch.Tensor, delta: float = 1.0) -> torch.Tensor:
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def shift_back(x: torch.Tensor, k: int) -> torch.Tensor:
    """x[t + k] at t, zero for the last k steps: (T, ...) -> (T, ...)."""
    return torch.cat([x[k:], torch.zeros_like(x[:k])]) if k else x


def pair_target(t_reward: torch.Tensor, t_cont: torch.Tensor, phi_next: torch.Tensor, perm: torch.Tensor,
                steps: int, gamma: float, alpha_r: float) -> torch.Tensor:
    """The released code's multi-step bisimulation target between imagined states i and perm(i), from the
    frozen teacher under the same actions: d_T = sum_k gamma^k prod_{m<=k} c_{t+m} (alpha_r |r^i_{t+k} -
    r^j_{t+k}| + gamma |phi(h^i_{t+k+1}) - phi(h^j_{t+k+1})|). t_reward, t_cont: (H, N); phi_next: (H, N, P)."""
    terms, conts = [], []
    r_j, phi_j = t_reward[:, perm], phi_next[:, perm]  # the partners j = perm(i), gathered once for all k
    for k in range(steps):
        d_r = (shift_back(t_reward, k) - shift_back(r_j, k)).abs()
        d_phi = (shift_back(phi_next, k) - shift_back(phi_j, k)).norm(dim=-1)
        terms.append(gamma ** k * (alpha_r * d_r + gamma * d_phi))
        conts.append(shift_back(t_cont, k))
    mask = torch.cumprod(torch.stack(conts), 0)  # (K, H, N): the window stops at the teacher's first terminal
    return (torch.stack(terms) * mask).sum(0)


def code_distill_losses(s_reward: torch.Tensor, t_reward: torch.Tensor, s_prior: torch.Tensor, t_prior: torch.Tensor,
                        s_deter: torch.Tensor, t_deter: torch.Tensor, pair_pred: torch.Tensor | None = None,
                        pair_goal: torch.Tensor | None = None, pair_mask: torch.Tensor | None = None) -> dict:
    """The released student's imagination terms (feezakk/dense-to-sparse, agent_student_bisim.py), on a
    student rollout and a frozen-teacher rollout from the same starts under the same actions, each a
    plain mean as there: imag_reward = MSE of the two reward heads' decoded values (the teacher's predicts
    the *dense* reward); imag_next_kl = KL(teacher prior || student prior) at steps 1..H summed over the S
    variables; imag_next_deter = MSE of the deter at 1..H, mean over elements; pair = Huber(pred - goal)
    weighted by the teacher's continuation. Teacher tensors are detached here."""
    out = {"imag_reward": (s_reward - t_reward.detach()).square().mean(),
           "imag_next_kl": categorical_kl(t_prior.detach(), s_prior).mean(),
           "imag_next_deter": (s_deter - t_deter.detach()).square().mean()}
    if pair_pred is not None:
        out["pair"] = (huber(pair_pred - pair_goal.detach()) * pair_mask).mean()
    return out


def check_finite(losses: dict, where: str) -> None:
    for k, v in losses.items():
        if not torch.isfinite(v).all():
            raise RpwdError(f"non-finite loss {k} = {v.item()} at {where}; stopped, last good checkpoint kept")


# =====================================================================================================
# Agent: world-model update, imagination from every posterior state, actor-critic update; and the
# student's teacher-facing extras (distillation, init, policy distillation) switched by the method row.
# =====================================================================================================


def actor_lr(tr: TrainConfig, step: int) -> float:
    """The actor's learning rate at env step `step`: ac_lr, or with ac_lr_end > 0 linear from ac_lr at the end of
    prefill to ac_lr_end at env_steps. A function of the step alone, so a resumed run continues the schedule."""
    if tr.ac_lr_end <= 0:
        return tr.ac_lr
    frac = min(1.0, max(0.0, (step - tr.prefill) / max(1, tr.env_steps - tr.prefill)))
    return tr.ac_lr + frac * (tr.ac_lr_end - tr.ac_lr)


def one_hot_actions(action: torch.Tensor, is_first: torch.Tensor, n: int = N_ACTIONS) -> torch.Tensor:
    return F.one_hot(action, n).float() * (~is_first).float().unsqueeze(-1)


class Agent(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m, tr = cfg.model, cfg.train
        self.wm = WorldModel(cfg)
        self.actor = Actor(self.wm.feat_dim, m.units, m.layers, N_ACTIONS, m.unimix)
        self.critic = mlp(self.wm.feat_dim, m.units, m.layers, m.bins, zero_out=True)
        self.slow_critic = mlp(self.wm.feat_dim, m.units, m.layers, m.bins, zero_out=True)
        self.slow_critic.load_state_dict(self.critic.state_dict())
        for p in self.slow_critic.parameters():
            p.requires_grad_(False)
        self.register_buffer("retnorm", torch.zeros(2))  # EMA of the 5th and 95th return percentiles
        self.device = torch.device(cfg.device)
        self.bf16 = use_bf16(tr.bf16, cfg.device)
        self.to(self.device)
        for conv in (self.wm.encoder, self.wm.decoder):  # oneDNN's fast conv layout
            conv.to(memory_format=torch.channels_last)
        self.twohot = TwoHot(m.bins, device=self.device, space=m.twohot)
        self.__dict__["last_imagined"] = None  # (start deter, start stoch, actions) of the last imagination
        wm_params = list(self.wm.parameters())
        if cfg.method_cfg.code_distill:  # the released code's phi head and its calibration, on the deter;
            # made last so every other module starts from the same weights as sparse_d's under one seed
            d = cfg.distill
            self.pair_phi = mlp(m.deter, m.units, m.layers, d.pair_dim).to(self.device)
            self.pair_calib = nn.Parameter(torch.tensor([1.0, 0.0], device=self.device))  # softplus scale, bias
            self.register_buffer("pair_ema", torch.ones((), device=self.device))  # EMA of the target's batch mean
            wm_params += list(self.pair_phi.parameters()) + [self.pair_calib]
        self.opt_wm = torch.optim.Adam(wm_params, lr=tr.wm_lr, eps=tr.wm_eps)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=tr.ac_lr, eps=tr.ac_eps)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=tr.ac_lr, eps=tr.ac_eps)
        self.__dict__["teacher"] = None  # a plain attribute: the teacher is never part of our state_dict

    def attach_teacher(self, teacher: "Agent | None") -> None:
        """Frozen teacher for distillation; kept out of this module's parameters and checkpoints."""
        self.__dict__["teacher"] = teacher

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def encode(self, img: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        """image_input (N, 3, H, W) and (N, 4) -> embedding (N, E), float32."""
        with self._autocast():
            return self.wm.encoder(img, vec).float()

    def decode(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with self._autocast():
            img, vec = self.wm.decoder(feat)
        return img.float(), vec.float()

    # ---- acting -------------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: dict, state, first: np.ndarray, greedy: bool = False) -> tuple[np.ndarray, tuple]:
        """One filtering + acting step for N envs in one batched forward. obs: stacked arrays (N, ...);
        state = (deter, stoch, prev one-hot action) or None; first (N,): envs whose episode starts here
        (their state restarts from the learned initial state). Returns actions (N,) and the new state."""
        n = len(first)
        bev = torch.as_tensor(obs["bev"], device=self.device)
        vec = torch.as_tensor(np.concatenate([obs["flags"], obs["goal"]], -1), device=self.device)
        embed = self.encode(image_input(bev), vec)
        if state is None:
            deter, stoch = self.wm.rssm.initial(n)
            prev = torch.zeros(n, N_ACTIONS, device=self.device)
        elif np.any(first):  # the initial state costs a prior pass: only on steps where an episode starts
            init_d, init_s = self.wm.rssm.initial(n)
            keep = torch.as_tensor(~np.asarray(first, bool), device=self.device).float().unsqueeze(-1)
            deter, stoch, prev = state
            deter = keep * deter + (1 - keep) * init_d
            stoch = keep.unsqueeze(-1) * stoch + (1 - keep).unsqueeze(-1) * init_s
            prev = prev * keep
        else:
            deter, stoch, prev = state
        deter = self.wm.rssm.deter_step(deter, stoch, prev)  # h_t; the prior p(z_t | h_t) is not needed to act
        post = self.wm.rssm.posterior(deter, self.wm.rssm.embed_proj(embed))
        stoch = self.wm.rssm.sample(post)
        logits = self.actor(feat_of(deter, stoch))
        a = logits.argmax(-1) if greedy else sample_index(logits.exp())
        return a.cpu().numpy(), (deter, stoch, F.one_hot(a, N_ACTIONS).float())

    def policy_step(self, obs: dict, state, greedy: bool = False):
        """act() for one env: obs is one env's dict; state None starts an episode."""
        a, state = self.act({k: np.asarray(v)[None] for k, v in obs.items()}, state,
                            np.array([state is None]), greedy)
        return int(a[0]), state

    # ---- learning -----------------------------------------------------------------------------------
    def to_tensors(self, seq: dict) -> dict:
        return {k: torch.as_tensor(np.asarray(v)).to(self.device) for k, v in seq.items()}

    def observe(self, b: dict, prior_deter: bool = False, img: torch.Tensor | None = None) -> dict:
        """Posterior/prior latents of a (B, T) batch; img is image_input of b["bev"] if already made."""
        B, T = b["reward"].shape
        img = image_input(b["bev"].flatten(0, 1)) if img is None else img
        embed = self.encode(img, torch.cat([b["flags"], b["goal"]], -1).flatten(0, 1))
        act = one_hot_actions(b["action"], b["is_first"])
        return self.wm.rssm.observe(embed.view(B, T, -1), act, b["is_first"], prior_deter=prior_deter)

    def world_model_loss(self, b: dict, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, dict, dict, torch.Tensor]:
        """Returns (total, logged terms, latents, per-sequence loss for priorities)."""
        tr = self.cfg.train
        need_prior_deter = self.teacher is not None and self.cfg.method_cfg.distill
        target = image_input(b["bev"].flatten(0, 1))  # (B*T, 3, H, W)
        lat = self.observe(b, prior_deter=need_prior_deter, img=target)
        feat = feat_of(lat["deter"], lat["stoch"])  # (B, T, F)
        B, T = feat.shape[:2]
        img, vec = self.decode(feat.flatten(0, 1))
        vec_t = symlog(torch.cat([b["flags"], b["goal"]], -1)).flatten(0, 1)
        per = {
            # one fused op: (img - target).square() took 3 passes forward and 4 backward over (B*T, 3, H, W)
            # (forward + backward at (512, 3, 64, 64): 40 -> 12 ms on the 2-core AMD EPYC without bf16 units, fp32)
            "image": F.mse_loss(img, target, reduction="none").sum((1, 2, 3)).view(B, T) * tr.image_scale,
            "vector": ((vec - vec_t) ** 2).sum(-1).view(B, T) * tr.vec_scale,
            "reward": self.twohot.loss(self.wm.reward(feat), b["reward"] * tr.reward_scale) * tr.reward_loss_scale,
            "cont": F.binary_cross_entropy_with_logits(self.wm.cont(feat).squeeze(-1).float(), 1 - b["is_terminal"].float(),
                                                       reduction="none") * tr.cont_scale,
        }
        if "head_w" in b:  # train.unbias_heads: the event rates of uniform replay, on oversampled features
            per["reward"], per["cont"] = per["reward"] * b["head_w"], per["cont"] * b["head_w"]
        dyn, rep = kl_losses(lat["post"], lat["prior"], tr.free_nats)
        per["dyn"], per["rep"] = dyn * tr.dyn_scale, rep * tr.rep_scale
        mask = b["mask"]
        w = mask if weights is None else mask * weights.unsqueeze(-1)
        denom = mask.sum().clamp(min=1)
        terms = {k: (v * w).sum() / denom for k, v in per.items()}
        seq_loss = (sum(per.values()) * mask).sum(1) / mask.sum(1).clamp(min=1)
        return sum(terms.values()), terms, lat, seq_loss.detach()

    def student_loss(self, b: dict, weights: torch.Tensor | None = None):
        """World-model loss plus, for distillation methods, the weighted latent alignment to the frozen
        teacher on the same batch. Returns (total, logs, latents, per-sequence loss, teacher latents)."""
        mc, d = self.cfg.method_cfg, self.cfg.distill
        total, terms, lat, seq_loss = self.world_model_loss(b, weights)
        logs = {f"wm/{k}": v.detach() for k, v in terms.items()}
        t_lat = None
        if self.teacher is not None and (mc.distill or mc.policy_distill):
            with torch.no_grad():
                t_lat = self.teacher.observe(b, prior_deter=mc.distill)
        if t_lat is not None and mc.distill:
            dl = distill_losses(lat, t_lat, b["mask"], d.deter_norm)
            weight = {"post_deter": d.post_deter, "post_stoch": d.post_stoch,
                      "prior_deter": d.prior_deter, "prior_stoch": d.prior_stoch}
            total = total + sum(weight[k] * v for k, v in dl.items())
            logs.update({f"distill/{k}": v.detach() for k, v in dl.items()})
        return total, logs, lat, seq_loss, t_lat

    def imagine(self, deter: torch.Tensor, stoch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Roll the prior H steps from N start states with the actor: feats (H + 1, N, F), actions (H, N) and
        the actor's log-probs at the H acting states (H, N, A). The log-probs carry the actor's gradient where
        grad is enabled (the dynamics never do), so the actor loss reuses them instead of a second actor pass."""
        feats, acts, logps = [feat_of(deter, stoch)], [], []
        for _ in range(self.cfg.train.horizon):
            logp = self.actor(feats[-1])
            a = sample_index(logp.detach().exp())
            with torch.no_grad():
                deter, prior = self.wm.rssm.img_step(deter, stoch, F.one_hot(a, N_ACTIONS).float())
                stoch = self.wm.rssm.sample(prior)
            feats.append(feat_of(deter, stoch))
            acts.append(a)
            logps.append(logp)
        return torch.stack(feats), torch.stack(acts), torch.stack(logps)

    @torch.no_grad()
    def imagined_targets(self, feats: torch.Tensor, start_w: torch.Tensor, crit_logits: torch.Tensor | None = None,
                         in_scale: torch.Tensor | None = None) -> dict:
        """Rewards, discounts, values, lambda-returns, weights and the return scale of an imagined rollout,
        all in float32 (the heads' matmuls may run in bf16). In bf16, gamma = 0.997 rounds to 0.99609 (a
        horizon of 256, not 333) and continuation probabilities in (0.996, 1) cannot be represented.
        crit_logits: the critic's logits on feats (H + 1, N, bins) if already computed; in_scale (N,) bool: the
        starts whose returns set the return scale (default all)."""
        tr = self.cfg.train
        reward = self.twohot.decode(self.wm.reward(feats[1:]))  # (H, N)
        disc = tr.gamma * torch.sigmoid(self.wm.cont(feats[1:]).squeeze(-1).float())  # d_t = gamma * P(cont)
        value = self.twohot.decode(self.critic(feats) if crit_logits is None else crit_logits)  # (H + 1, N)
        ret = lambda_return(reward, disc, value, tr.lam)  # (H, N)
        weight = start_w * torch.cumprod(torch.cat([torch.ones_like(disc[:1]), disc[:-1]]), 0)
        kept = ret if in_scale is None or not in_scale.any() else ret[:, in_scale]
        lo, hi = torch.quantile(kept.flatten(), torch.tensor([0.05, 0.95], device=ret.device))
        self.retnorm.mul_(tr.retnorm_decay).add_((1 - tr.retnorm_decay) * torch.stack([lo, hi]))
        scale = torch.clamp(self.retnorm[1] - self.retnorm[0], min=1.0)
        return {"reward": reward, "disc": disc, "value": value, "ret": ret, "weight": weight, "scale": scale}

    def actor_critic_loss(self, lat: dict, b: dict) -> tuple[torch.Tensor, torch.Tensor, dict]:
        tr = self.cfg.train
        start_w = (b["mask"] * (1 - b["is_terminal"].float())).flatten()  # no imagining past a terminal
        start = (lat["deter"].flatten(0, 1).detach(), lat["stoch"].flatten(0, 1).detach())
        # the actor's and the critic's forward passes each serve both the targets and the loss: one pass of
        # each over the H * N imagined states instead of two (a full update 3.4-3.9% faster at the cpu preset and
        # 5.6-11% at the reference sizes, paired runs on the 2-core AMD EPYC without bf16 units, fp32; the same
        # losses to float rounding)
        feats, acts, logp = self.imagine(*start)  # logp (H, N, A) with the actor's gradient
        crit_all = self.critic(feats)  # (H + 1, N, bins) with the critic's gradient
        with torch.no_grad():
            self.__dict__["last_imagined"] = (*start, acts)
            # the return scale comes from the starts a loss can use: the steps HER's mask drops (after a relabelled
            # success; a copy min_goal_dist masks out) would set it from returns no loss sees. A plain replay
            # batch has mask 1 everywhere, so for it nothing changes (terminal starts stay in, as in DreamerV3)
            tg = self.imagined_targets(feats, start_w, crit_all.detach(), b["mask"].flatten() > 0)
            ret, value, scale = tg["ret"], tg["value"], tg["scale"]
            adv = (ret - value[:-1]) / scale
            slow = self.slow_critic(feats[:-1]).float().softmax(-1)
        weight, reward = tg["weight"], tg["reward"]
        ent = -(logp.exp() * logp).sum(-1)
        logp_a = logp.gather(-1, acts.unsqueeze(-1)).squeeze(-1)
        actor_loss = -(weight * (logp_a * adv + tr.entropy * ent)).mean()
        def critic_term(logits, target, slow_probs):  # two-hot loss + regulariser toward the slow critic
            return self.twohot.loss(logits, target) - tr.slowreg * (slow_probs * logits.float().log_softmax(-1)).sum(-1)

        critic_loss = (weight * critic_term(crit_all[:-1], ret, slow)).mean()
        logs = {}
        if tr.repval:  # the imagination's start states are the replay's posteriors: crit_all[0] is V on replay
            B, T = b["reward"].shape
            with torch.no_grad():
                rep_ret, rep_w = replay_returns(b["reward"] * tr.reward_scale, b["is_terminal"], b["is_first"],
                                                ret[0].view(B, T), tr.gamma, tr.lam)  # (B, T - 1)
                rep_w = rep_w * b["mask"][:, :-1]
            rep = critic_term(crit_all[0].view(B, T, -1)[:, :-1], rep_ret, slow[0].view(B, T, -1)[:, :-1])
            repval = (rep_w * rep).mean()
            critic_loss = critic_loss + tr.repval * repval
            logs = {"repval": repval.detach(), "rep_return": rep_ret.mean().detach()}
        return actor_loss, critic_loss, {"actor": actor_loss.detach(), "critic": critic_loss.detach(),
                                         "entropy": ent.mean().detach(), "imag_return": ret.mean().detach(),
                                         "imag_reward": reward.mean().detach(), "return_scale": scale, **logs}

    def wm_step(self, b: dict, weights: torch.Tensor | None = None, where: str = ""):
        """One optimiser step of the (student) world-model loss. Returns (logs, latents, seq loss, teacher latents)."""
        with self._autocast():
            wm_loss, logs, lat, seq_loss, t_lat = self.student_loss(b, weights)
        check_finite({"world_model": wm_loss}, where)
        self.opt_wm.zero_grad(set_to_none=True)
        wm_loss.backward()
        logs["wm/grad_norm"] = nn.utils.clip_grad_norm_(self.wm.parameters(), self.cfg.train.wm_clip)
        self.opt_wm.step()
        return logs, lat, seq_loss, t_lat

    def ac_step(self, lat: dict, b: dict, t_lat: dict | None = None, where: str = "") -> dict:
        """One optimiser step of actor and critic in imagination, then the slow-critic EMA. For sparse_pd the
        actor also gets + KL(teacher actor || student actor) on the replay's posterior states."""
        tr = self.cfg.train
        with self._autocast():
            actor_loss, critic_loss, logs = self.actor_critic_loss(lat, b)
        logs = {f"ac/{k}": v for k, v in logs.items()}
        if t_lat is not None and self.cfg.method_cfg.policy_distill:
            with torch.no_grad():
                t_logp = self.teacher.actor(feat_of(t_lat["deter"], t_lat["stoch"]))
            s_logp = self.actor(feat_of(lat["deter"], lat["stoch"]).detach())
            pd = ((t_logp.exp() * (t_logp - s_logp)).sum(-1) * b["mask"]).sum() / b["mask"].sum()
            actor_loss = actor_loss + self.cfg.distill.policy * pd
            logs["distill/policy"] = pd.detach()
        check_finite({"actor": actor_loss, "critic": critic_loss}, where)
        self.opt_actor.zero_grad(set_to_none=True)
        self.opt_critic.zero_grad(set_to_none=True)
        (actor_loss + critic_loss).backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), tr.ac_clip)
        nn.utils.clip_grad_norm_(self.critic.parameters(), tr.ac_clip)
        self.opt_actor.step()
        self.opt_critic.step()
        with torch.no_grad():
            for s, p in zip(self.slow_critic.parameters(), self.critic.parameters()):
                s.lerp_(p, tr.slow_rate)
        return logs

    def _phi(self, deter: torch.Tensor) -> torch.Tensor:
        z = self.pair_phi(deter).float()
        return z / (z.norm(dim=-1, keepdim=True) + 1e-6)

    def code_step(self, t_lat: dict, where: str = "") -> dict:
        """sparse_d_code: the released code's second world-model step (its 'pcb_only' phase), after the
        actor-critic step. From the imagination's start states (the student's posteriors, detached) the
        student's RSSM is re-rolled with gradient under the actor's imagined actions (detached), and the
        frozen teacher from its own posteriors of the same batch under the same actions. Gradients reach
        the student's RSSM, reward head, phi head and calibration; never the actor or the teacher.
        Departure: the kit's reward heads are two-hot, so their "mean" is the decoded value."""
        d = self.cfg.distill
        deter, stoch, acts = self.last_imagined
        t_deter, t_stoch = t_lat["deter"].flatten(0, 1).detach(), t_lat["stoch"].flatten(0, 1).detach()
        with self._autocast():
            s_d, s_p, s_feat = [], [], [feat_of(deter, stoch)]
            t_d, t_p, t_feat = [], [], [feat_of(t_deter, t_stoch)]
            for a in F.one_hot(acts, N_ACTIONS).float():  # a_t, t = 0..H-1
                # both rollouts share their sampling noise (common random numbers), so the terms measure the
                # two models' difference, not sampling noise; the released code draws the two independently
                u = torch.rand(*stoch.shape[:-1], 1, device=self.device)
                deter, prior = self.wm.rssm.img_step(deter, stoch, a)
                stoch = self.wm.rssm.sample(prior, u)
                s_d.append(deter), s_p.append(prior), s_feat.append(feat_of(deter, stoch))
                with torch.no_grad():
                    t_deter, t_prior = self.teacher.wm.rssm.img_step(t_deter, t_stoch, a)
                    t_stoch = self.teacher.wm.rssm.sample(t_prior, u)
                    t_d.append(t_deter), t_p.append(t_prior), t_feat.append(feat_of(t_deter, t_stoch))
            s_feat, t_feat = torch.stack(s_feat[:-1]), torch.stack(t_feat[:-1])  # states 0..H-1, as released
            s_reward = self.twohot.decode(self.wm.reward(s_feat))
            with torch.no_grad():
                t_reward = self.teacher.twohot.decode(self.teacher.wm.reward(t_feat))  # the teacher's dense reward x100
                t_cont = (self.teacher.wm.cont(t_feat).squeeze(-1).float() > 0).float()  # the mode
            pair = {}
            if d.pair:
                s_now = s_feat[..., :self.cfg.model.deter]  # the student's deter at 0..H-1, (H, N, D)
                perm = torch.randperm(s_now.shape[1], device=self.device)
                phi = self._phi(s_now)
                gap = (phi - phi[:, perm]).norm(dim=-1)  # (H, N)
                with torch.no_grad():
                    goal = pair_target(t_reward, t_cont, self._phi(torch.stack(t_d)), perm, d.pair_steps,
                                       d.pair_gamma, d.pair_alpha_r)
                    self.pair_ema.mul_(0.99).add_(0.01 * (goal * t_cont).sum() / (t_cont.sum() + 1e-6))
                    goal = (goal / (self.pair_ema + 1e-6)).clamp(0.0, d.pair_clip)
                pred = F.softplus(self.pair_calib[0]) * gap + self.pair_calib[1].clamp(min=0.0)
                pair = {"pair_pred": pred, "pair_goal": goal, "pair_mask": t_cont}
            terms = code_distill_losses(s_reward, t_reward, torch.stack(s_p), torch.stack(t_p),
                                        torch.stack(s_d).float(), torch.stack(t_d).float(), **pair)
        weight = {"imag_reward": d.imag_reward, "imag_next_kl": d.imag_next_kl, "imag_next_deter": d.imag_next_deter,
                  "pair": d.pair}
        loss = sum(weight[k] * v for k, v in terms.items())
        check_finite({"code_distill": loss}, where)
        self.opt_wm.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_([p for g in self.opt_wm.param_groups for p in g["params"]], self.cfg.train.wm_clip)
        self.opt_wm.step()
        return {f"distill/{k}": v.detach() for k, v in terms.items()}

    def update(self, seq: dict, weights: np.ndarray | None = None, where: str = "") -> tuple[dict, np.ndarray]:
        """One update of world model, actor and critic on a (B, T) batch; weights (B,) are importance
        weights of prioritised replay. Returns the logged scalars and each sequence's model loss."""
        b = self.to_tensors(seq)
        w = None if weights is None else torch.as_tensor(weights, device=self.device)
        logs, lat, seq_loss, t_lat = self.wm_step(b, w, where)
        logs.update(self.ac_step(lat, b, t_lat, where))
        d = self.cfg.distill
        if self.cfg.method_cfg.code_distill and t_lat is not None and (d.imag_reward or d.imag_next_kl
                                                                       or d.imag_next_deter or d.pair):
            logs.update(self.code_step(t_lat, where))
        return {k: float(v) for k, v in logs.items()}, seq_loss.cpu().numpy()


# =====================================================================================================
# Training: collect with the current actor, replay at `train_ratio`, checkpoint atomically, resume.
# =====================================================================================================

CKPT_FORMAT = 1
RESUME_FREE_KEYS = {"out", "device", "teacher", "train.threads", "train.env_steps", "train.eval_every",
                    "train.eval_episodes", "train.eval_per_route", "train.log_every", "train.ckpt_every", "train.ckpt_minutes",
                    "train.guest_reading"}
# one task's reward and view knobs never touch the other task's runs, so resuming ignores them; so does a knob added to
# the kit after the run was made, where it holds its default (the run behaved as that default)
OTHER_TASK_KEYS = {
    "lane": {f"env.{f.name}" for f in dataclasses.fields(EnvConfig) if f.name.startswith(("ot_", "lead_"))},
    "overtake": {f"env.{f.name}" for f in dataclasses.fields(EnvConfig)
                 if f.name.startswith("lane_") and f.name != "lane_width"} | {"env.bev_metres", "env.bev_behind"},
}


# the knobs each part of a method row reads (a MethodConfig flag or property), so resuming a run ignores those of the
# parts its method does not use: a dense-reward teacher's sparse reward, another method's distillation weights
METHOD_READS = {"sparse_reward": {"env.success_reward", "env.collision_penalty"},
                "distill": {f"distill.{k}" for k in ("post_deter", "post_stoch", "prior_deter", "prior_stoch",
                                                     "deter_norm")},
                "code_distill": {f"distill.{k}" for k in ("imag_reward", "imag_next_kl", "imag_next_deter", "pair",
                                                          "pair_dim", "pair_steps", "pair_gamma", "pair_alpha_r",
                                                          "pair_clip")},
                "policy_distill": {"distill.policy"}}

# what a run made before a knob existed behaved as, where the knob's default is another form: resuming such a run
# is refused unless the knob is set to its old form, instead of going on under a loss it did not start with
LEGACY_VALUES = {"distill.deter_norm": "sum"}


def unread_method_keys(mc: MethodConfig) -> set[str]:
    read = set().union(*(keys for part, keys in METHOD_READS.items() if getattr(mc, part)))
    return set().union(*METHOD_READS.values()) - read


def flatten(d: dict | list, prefix: str = "", lists: bool = False) -> dict:
    """{"a": {"b": 1}} -> {"a.b": 1}; with lists=True a list's items too, by index ({"a": [5]} -> {"a.0": 5})."""
    out = {}
    for k, v in (enumerate(d) if isinstance(d, list) else d.items()):
        deeper = isinstance(v, dict) or (lists and isinstance(v, list))
        out.update(flatten(v, f"{prefix}{k}.", lists) if deeper else {f"{prefix}{k}": v})
    return out


def config_diff(old: dict, new: dict, ignore: set[str]) -> list[str]:
    """The keys whose values differ between a run's stored config and another, both flattened, less `ignore`. A
    knob the stored run predates counts as its LEGACY_VALUES form, or as the other's value where that is the
    knob's default (the run behaved as that default)."""
    old = {**LEGACY_VALUES, **old}
    added_at_default = {k for k, v in flatten(dataclasses.asdict(Config())).items() if k not in old and new.get(k) == v}
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in ignore | added_at_default)


def resolve(path: str | Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else ROOT / p


def run_path(out: str | Path, task: str, method: str, seed: int) -> Path:
    """The one run-directory layout: <out>/<task>/<method>/seed<N>."""
    return resolve(out) / task / method / f"seed{seed}"


def run_dir(cfg: Config) -> Path:
    return run_path(cfg.out, cfg.task, cfg.method, cfg.seed)


def agent_file(run: str | Path) -> Path:
    """The file holding a run's agent: best.pt where train.keep_best kept one, else checkpoint.pt."""
    rd = resolve(run)
    return rd / "best.pt" if (rd / "best.pt").exists() else rd / "checkpoint.pt"


def run_progress(agent_path: Path, ck: dict) -> dict | None:
    """The state (step, finished) of the run an agent file belongs to, given that file's checkpoint: best.pt's own
    is that of its best evaluation, so the run's is checkpoint.pt's beside it, mapped rather than read; None for a
    best.pt with no checkpoint.pt beside it."""
    if agent_path.name != "best.pt":
        return ck["state"]
    run_ck = agent_path.parent / "checkpoint.pt"
    return load_checkpoint(run_ck, mmap=True)["state"] if run_ck.exists() else None


def teacher_path(cfg: Config) -> Path:
    """The teacher's file: cfg.teacher as given, or through agent_file where it names a run directory, else the
    same seed's dense run under cfg.out through agent_file (best.pt where the teacher kept its best)."""
    if not cfg.teacher:
        return agent_file(run_path(cfg.out, cfg.task, "dense", cfg.seed))
    path = resolve(cfg.teacher)
    return agent_file(path) if path.is_dir() else path


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY if path.is_dir() else os.O_RDWR)  # Windows' fsync wants a file open for writing
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write) -> None:
    """write(tmp) fills a temp file in the same folder, then it is renamed over `path`: a kill mid-write leaves
    the previous file, never a truncated one. The file is flushed to disk before the rename and the folder after
    it, so a power loss or a VM that dies leaves the old file or the new one too (a rename alone can reach the
    disk before the data it names); 0.2 s for a 100 MB checkpoint on the Zen 3 EPYC's disk, every few minutes."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        fsync_path(tmp)
    except BaseException:  # a full disk or Ctrl-C mid-write: the part written would only hold its space
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    if os.name == "posix":  # a folder can be opened and synced there, not on Windows
        fsync_path(path.parent)


@contextlib.contextmanager
def stop_at_round_end():
    """During training, SIGINT (Ctrl-C) and SIGTERM (a scheduler, `kill`, `timeout`) ask the loop to finish the env
    round under way, write a checkpoint and stop, instead of losing the work since the last one; a second signal
    stops at once. Yields the list the signal's name is appended to. An ignored SIGINT (a background job's) stays
    ignored; off the main thread, where Python runs no handlers, nothing changes."""
    asked: list[str] = []

    def handler(signum, frame):
        if asked:
            raise KeyboardInterrupt
        asked.append(signal.Signals(signum).name)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, handler)
    try:
        yield asked
    finally:
        for sig, h in previous.items():
            signal.signal(sig, signal.SIG_DFL if h is None else h)


def save_checkpoint(path: Path, payload: dict) -> None:
    write_atomic(path, lambda tmp: torch.save(payload, tmp))


def write_text_atomic(path: Path, text: str) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(text))


def load_checkpoint(path: Path, mmap: bool = False) -> dict:
    """mmap=True maps the file instead of reading it: a caller that wants only the run's state skips the replay
    (most of a training checkpoint's 100 MB at the cpu preset)."""
    if not path.exists():
        raise RpwdError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:  # truncated, not a zip, foreign pickle...
        raise RpwdError(f"corrupt checkpoint {path} ({type(e).__name__}); not loaded") from None
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT or "agent" not in ck:
        raise RpwdError(f"{path} is not an rpwd checkpoint (format {CKPT_FORMAT}); not loaded")
    return ck


def load_weights(agent: "Agent", ck: dict, path: Path) -> None:
    """agent.load_state_dict(ck["agent"]), with a one-line error where the checkpoint's tensors do not fit
    (a checkpoint made by a version of the kit whose networks differ)."""
    try:
        agent.load_state_dict(ck["agent"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()[1:2] or [str(e)]
        raise RpwdError(f"{path} does not fit this version's networks ({first[0].strip()}); not loaded") from None


def config_from_checkpoint(ck: dict) -> Config:
    return build_dataclass(Config, yaml.safe_load(ck["config"]))


def load_teacher(cfg: Config) -> Agent:
    """The frozen teacher: same task, same latent shapes, eval mode, no gradients."""
    path = teacher_path(cfg)
    if not path.exists():
        raise RpwdError(f"method {cfg.method} needs a teacher checkpoint, none at {path}; make it with: "
                        f"python rpwd.py --stage teacher --task {cfg.task} --preset {cfg.preset} --seed {cfg.seed}")
    if path.name == "checkpoint.pt" and (path.parent / "best.pt").exists():
        # easy to mistake: a keep_best teacher's final weights are not the teacher its eval.json reports
        print(f"note: {path} holds the teacher's final weights; its run kept its best in best.pt, which eval.json "
              f"reports and the default reads (pass the run directory for it)", file=sys.stderr)
    ck = load_checkpoint(path)
    tcfg = config_from_checkpoint(ck)
    tcfg.device = cfg.device  # the teacher runs where the student runs
    if tcfg.task != cfg.task:
        raise RpwdError(f"teacher {path} was trained on task {tcfg.task!r}, not {cfg.task!r}")
    if tcfg.method != "dense":
        raise RpwdError(f"teacher {path} is a {tcfg.method!r} run; a teacher is a 'dense' run")
    mine, theirs = latent_shapes(cfg), latent_shapes(tcfg)
    diff = [f"{k} {theirs[k]} (teacher) vs {mine[k]} (student)" for k in mine if mine[k] != theirs[k]]
    if diff:
        raise RpwdError(f"teacher {path} has other latent sizes: {', '.join(diff)}")
    run = run_progress(path, ck) or {"finished": None}  # a best.pt alone: its run's progress is unknown
    if run["finished"] is False:  # killed part-way, or still training beside this student
        print(f"note: the teacher's run {path.parent} has not finished (env step {run['step']} of "
              f"{tcfg.train.env_steps}); this student reads it part-way. Rerun the teacher's command to finish it",
              file=sys.stderr)
    teacher = Agent(tcfg)
    load_weights(teacher, ck, path)
    # which teacher this is, for the student's argv.json: best.pt and checkpoint.pt of one run differ
    teacher.source = {"path": str(path), "env_step": ck["state"]["step"], "run_finished": run["finished"]}
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


class Progress:
    """One status line: env steps, rate, ETA and the last episode; redrawn in place on a terminal. The rate
    and ETA come from the current phase only (prefill runs far faster than training), and a window restarts
    after each evaluation, so the first line after prefill already shows the training rate. Evaluation counts
    episodes instead (updates=None: no update rate)."""
    drawn = False  # a terminal line drawn and not ended: main() ends it before an error, which would land on it

    def __init__(self, label: str, total: int, start: int, prefill: int = 0, unit: str = "env steps"):
        self.label, self.total, self.prefill, self.unit = label, total, prefill, unit  # unit: "env steps" or "episodes"
        self.tty = sys.stderr.isatty()
        self.phase, self.last_print = "prefill", 0.0
        self.t0, self.step0, self.upd0 = time.time(), start, 0
        self.run = (self.t0, start)  # the closing line reports the whole run's rate

    def start_phase(self, phase: str, step: int, updates: int) -> None:
        self.phase, self.t0, self.step0, self.upd0 = phase, time.time(), step, updates

    def show(self, step: int, updates: int, u0: int, extra: str, force: bool = False) -> None:
        now = time.time()
        el = now - self.t0
        if not force and (now - self.last_print < (1.0 if self.tty else 30.0) or el < (1.0 if self.tty else 10.0)):
            return
        self.last_print = now
        sps = (step - self.step0) / max(el, 1e-9)
        ups = (updates - self.upd0) / max(el, 1e-9) if updates is not None else None
        if force:
            sps = (step - self.run[1]) / max(now - self.run[0], 1e-9)
            ups = (updates - u0) / max(now - self.run[0], 1e-9) if updates is not None else None
        todo, what = (self.prefill - step, "prefill ETA") if self.phase == "prefill" else (self.total - step, "ETA")
        eta = todo / sps if sps > 0 else float("inf")
        eta_s = what + (" ?" if not math.isfinite(eta) else f" {int(eta // 60)}m{int(eta % 60):02d}s")
        frac = step / max(self.total, 1)
        bar = "#" * int(20 * frac) + "-" * (20 - int(20 * frac))
        rate = f"{sps:.0f} env/s | {ups:.2f} upd/s" if ups is not None else f"{sps:.2f} {self.unit}/s"
        line = f"{self.label} [{bar}] {step}/{self.total} {self.unit} | {rate} | {eta_s} | {extra}"
        sys.stderr.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        sys.stderr.flush()
        Progress.drawn = self.tty

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
        Progress.drawn = False

    @staticmethod
    def end_line() -> None:
        if Progress.drawn:
            sys.stderr.write("\n")
            Progress.drawn = False


def episode_metrics(infos: list[dict]) -> dict:
    """Per-episode numbers the paper reports, from the info trace (reset info first)."""
    steps = infos[1:]
    m = {"success": float(infos[-1]["success"]), "collisions": float(sum(i["collision"] for i in steps)),
         "lane_invasions": float(sum(i["lane_invasion"] for i in steps)),
         "km": float(sum(i["distance"] for i in steps)) / 1000.0,
         "off_centre": float(np.mean([abs(i["lateral_offset"]) for i in steps])) if steps else 0.0,
         "steps": len(steps), "termination": infos[-1].get("termination", "")}
    if "overtaken" in infos[-1]:
        m["overtaken"] = float(any(i["overtaken"] for i in infos))
        m["exceed"] = float(any(i["exceed"] for i in infos))
    return m


def aggregate(episodes: list[dict]) -> dict:
    """Success/overtaken/exceed in %, events per km over the total distance, off-centre as the mean of
    per-episode step means."""
    km = sum(e["km"] for e in episodes)
    out = {"episodes": len(episodes), "success": 100.0 * float(np.mean([e["success"] for e in episodes])),
           "coll_per_km": sum(e["collisions"] for e in episodes) / km if km > 0 else 0.0,
           "lane_inv_per_km": sum(e["lane_invasions"] for e in episodes) / km if km > 0 else 0.0,
           "off_centre": float(np.mean([e["off_centre"] for e in episodes])), "km": km}
    for k in ("overtaken", "exceed"):
        if all(k in e for e in episodes):
            out[k] = 100.0 * float(np.mean([e[k] for e in episodes]))
    # the models' calibration (run_policy_episodes), in env reward units: a critic that has converged for this
    # policy matches the discounted returns on average, and a reward head that has learnt the reward matches
    # the rewards received
    for k in ("return", "value_t0", "disc_return", "value_mean", "return_to_go_mean", "reward_pred", "reward_seen"):
        if all(k in e for e in episodes):
            out[k] = float(np.mean([e[k] for e in episodes]))
    # ... and on the steps that ended an episode (not by the time limit): a world model that has not learnt its
    # crashes or its goal predicts there the reward of an ordinary step and a continuation near 1
    ended = [e for e in episodes if "terminal_cont" in e]
    if ended:
        out["terminal_steps"] = len(ended)
        for k in ("terminal_reward_pred", "terminal_reward_seen", "terminal_cont"):
            out[k] = float(np.mean([e[k] for e in ended]))
        crashes = [e for e in ended if e.get("terminal_crash_seen")]  # ... and on the crashes: did it see them?
        if crashes:
            out["crash_steps"] = len(crashes)
            out["crash_flag_pred"] = float(np.mean([e["terminal_crash_pred"] for e in crashes]))
    return out


def stack_obs(obs: list[dict]) -> dict:
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}


def run_policy_episodes(envs: list, agent: "Agent", jobs: list[tuple[int, int]], greedy: bool = True,
                        on_episode: Callable[[], None] | None = None) -> list[dict]:
    """Episodes of the agent's policy in parallel, one batched forward per step over every env. jobs: one
    (route, seed) per episode, handed to envs as they come free; an env with no job left idles. Returns
    run_episode-like dicts in job order: infos, return, and how well the agent's models know the episode, all
    in env reward units: the critic's value of the first state (value_t0) against the discounted return
    sum_t gamma^t r_t (disc_return); the critic's mean value over the states it acted in (value_mean) against
    the mean discounted return-to-go from them (return_to_go_mean); the reward head's mean prediction on the
    posteriors after the first, the last included (reward_pred), against the mean reward that came with those
    observations (reward_seen); on the step that ended an episode, the reward and continuation heads and the
    collision flag decoded from the latent (terminal_crash_pred) beside the one observed. on_episode is called
    as each episode ends (a progress line)."""
    queue, out = list(enumerate(jobs)), [None] * len(jobs)
    cur = [None] * len(envs)  # per env: the job's index, last obs, infos, rewards, critic values, reward predictions
    state, first = None, np.zeros(len(envs), bool)
    gamma, scale = agent.cfg.train.gamma, agent.cfg.train.reward_scale
    to_env = lambda logits: agent.twohot.decode(logits).cpu().numpy() / scale  # a head's value in env units
    rng_devices = [torch.device(agent.device).index or 0] if str(agent.device).startswith("cuda") else []

    def start(k: int) -> None:
        if queue:
            j, (route, seed) = queue.pop(0)
            obs, info = envs[k].reset(seed=seed, options={"route": route})
            cur[k], first[k] = {"job": j, "obs": obs, "infos": [info], "r": [], "v": [], "pred": []}, True
        else:
            cur[k] = None

    def finish(c: dict) -> dict:
        r, v = np.array(c["r"]), np.array(c["v"])  # r[t] came with obs t + 1; v[t] = V(s_t), t < len(r)
        g, to_go = 0.0, np.zeros(len(r))  # G_t = r[t] + gamma G_{t+1}
        for t in reversed(range(len(r))):
            g = to_go[t] = r[t] + gamma * g
        out = {"infos": c["infos"], "return": float(r.sum()), "value_t0": float(v[0]), "disc_return": float(to_go[0]),
               "value_mean": float(v.mean()), "return_to_go_mean": float(to_go.mean()),
               "reward_pred": float(np.mean(c["pred"])), "reward_seen": float(r.mean())}  # pred[t] predicts r[t]
        if c.get("terminal"):  # the step that ended it (a collision, the goal): what imagination must foresee
            out.update(terminal_reward_pred=c["pred"][-1], terminal_reward_seen=float(r[-1]), terminal_cont=c["cont"],
                       terminal_crash_pred=c["crash"], terminal_crash_seen=float(c["obs"]["flags"][0]))
        return out

    for k in range(len(envs)):
        start(k)
    idle = next(c["obs"] for c in cur if c is not None)  # an observation to feed idle envs
    while any(c is not None for c in cur):
        acts, state = agent.act(stack_obs([c["obs"] if c else idle for c in cur]), state, first.copy(), greedy)
        with torch.no_grad():  # critic and reward head on the posteriors the actor just used
            feat = feat_of(state[0], state[1])
            v, pred = to_env(agent.critic(feat)), to_env(agent.wm.reward(feat))
        ends = {}  # env -> its episode, if it ended this step
        was_first, first[:] = first.copy(), False  # start() below marks the next episodes' first steps
        for k, c in enumerate(cur):
            if c is None:
                continue
            c["v"].append(float(v[k]))
            if not was_first[k]:  # the reward that came with this observation, as the world model predicts it
                c["pred"].append(float(pred[k]))
            obs, r, term, trunc, info = envs[k].step(int(acts[k]))
            c["obs"] = obs
            c["r"].append(float(r))
            c["infos"].append(info)
            if term or trunc:
                ends[k], c["terminal"] = c, bool(term)
        if ends:  # the reward and continuation heads on the last observations too (a sparse reward comes only there)
            idx = sorted(ends)
            with torch.random.fork_rng(devices=rng_devices), torch.no_grad():  # leaves the policy's draws as they were
                _, (d, z, _) = agent.act(stack_obs([ends[k]["obs"] for k in idx]), tuple(x[idx] for x in state),
                                         np.zeros(len(idx), bool), greedy)
                feat = feat_of(d, z)
                last = to_env(agent.wm.reward(feat))
                last_cont = torch.sigmoid(agent.wm.cont(feat).squeeze(-1).float()).cpu().numpy()
                # the collision flag the latent carries: the decoder's vector head only (its image would be thrown
                # away), under the autocast agent.decode runs it in (bf16 where train.bf16 is on)
                with agent._autocast():
                    crash = symexp(agent.wm.decoder.vec(feat)[:, 0].float()).cpu().numpy()
            for i, k in enumerate(idx):
                ends[k]["pred"].append(float(last[i]))
                ends[k]["cont"], ends[k]["crash"] = float(last_cont[i]), float(crash[i])
                out[ends[k]["job"]] = finish(ends[k])
                if on_episode:
                    on_episode()
                start(k)
    return out


def policy_episodes(agent: Agent, cfg: Config, split: str, episodes: int | None, seed: int = 0,
                    greedy: bool = True, n_envs: int = 16, on_episode: Callable[[], None] | None = None) -> list[dict]:
    """Episodes cycling through the split's routes (every route once when episodes is None), up to
    n_envs at a time; episode e starts route e % routes with seed + e (spawn jitter varies with it)."""
    env_kw = dataclasses.asdict(cfg.env)
    envs = [make_env(cfg.task, split, cfg.method_cfg.reward, **env_kw)]
    routes = [r.name for r in envs[0].routes]
    n = len(routes) if episodes is None else episodes
    envs += [make_env(cfg.task, split, cfg.method_cfg.reward, **env_kw) for _ in range(min(n, n_envs) - 1)]
    eps = run_policy_episodes(envs, agent, [(e % len(routes), seed + e) for e in range(n)], greedy, on_episode)
    return [{**episode_metrics(ep["infos"]), **{k: v for k, v in ep.items() if k != "infos"},
             "route": routes[e % len(routes)]} for e, ep in enumerate(eps)]


def read_jsonl(path: Path, cut_tail: bool = False) -> list[tuple[str, dict]]:
    """A JSON-lines file's (line, row) pairs (metrics.jsonl, matrix_log.jsonl). cut_tail=True drops a last line cut
    short (a write that ran out of disk): resuming redoes every row after its checkpoint anyway. Any other
    unreadable line fails with its number."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    out = []
    for i, line in enumerate(lines, 1):
        try:
            out.append((line, json.loads(line)))
        except ValueError:
            if cut_tail and i == len(lines):
                break
            raise RpwdError(f"unreadable row {i} of {path}: {line[:60]!r}") from None
    return out


def train(cfg: Config, argv: list[str] | None = None) -> Path:
    """Train cfg.method on cfg.task; resumes from the run directory's checkpoint. Returns the run dir."""
    if not isinstance(cfg, Config):
        raise RpwdError(f"train() takes a Config, e.g. rpwd.load_config('smoke', 'lane', 'dense'), "
                        f"not {type(cfg).__name__} {cfg!r:.60}")
    check_config(cfg)
    tr, mc = cfg.train, cfg.method_cfg
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise RpwdError(f"device {cfg.device!r} asked for, but torch sees no CUDA device; use --device cpu")
    rd = run_dir(cfg)
    ckpt_path = rd / "checkpoint.pt"
    torch.set_num_threads(tr.threads)
    torch.manual_seed(cfg.seed)
    label = f"{cfg.method} {cfg.task} seed{cfg.seed}"
    cfg_dict = dataclasses.asdict(cfg)
    cfg_yaml = yaml.safe_dump(cfg_dict, sort_keys=False)
    # mapped, not read: a finished run (a matrix rerun skips every one) needs only the state, not the 100 MB of
    # replay and weights, and is told so before a teacher, an agent or envs are built for it
    ck = load_checkpoint(ckpt_path, mmap=True) if ckpt_path.exists() else None
    if ck is not None:
        old_cfg, new_cfg = flatten(yaml.safe_load(ck["config"])), flatten(cfg_dict)
        diff = config_diff(old_cfg, new_cfg, RESUME_FREE_KEYS | OTHER_TASK_KEYS[cfg.task] | unread_method_keys(mc))
        if diff:
            raise RpwdError(f"{rd} holds a run with another config ({', '.join(diff[:5])}); "
                            f"use another --out or remove the run directory")
        if ck["state"]["finished"] and ck["state"]["step"] >= tr.env_steps:
            # knobs read only while training (all resume-free, so the diff above let them through): said, not
            # dropped in silence
            unread = [k for k in config_diff(old_cfg, new_cfg, set()) if k.startswith(("train.eval", "train.log",
                                                                                        "train.ckpt"))]
            note = f"; a finished run does not read {', '.join(unread)} again" if unread else ""
            if any(k.startswith("train.eval") for k in unread):
                note += " (--stage eval --run DIR --episodes N evaluates again)"
            print(f"{label}: already finished at {ck['state']['step']} env steps; nothing to do ({rd}){note}")
            return rd
        ck = load_checkpoint(ckpt_path)  # a resume reads it all: Adam would keep the mapped tensors, not copies
    note = cpu_note(cfg)
    if note:
        print(f"note: {note}", file=sys.stderr)
    teacher = load_teacher(cfg) if mc.uses_teacher else None
    rd.mkdir(parents=True, exist_ok=True)  # after the teacher: a refused one leaves no empty run directory
    agent = Agent(cfg)
    envs = [make_env(cfg.task, "train", mc.reward, **dataclasses.asdict(cfg.env)) for _ in range(tr.envs)]
    replay = Replay(tr.replay_capacity, envs[0].observation_space["bev"].shape, cfg.seed, tr.prioritized, tr.alpha,
                    tr.beta, streams=tr.envs)  # one ring per env, so no sequence mixes two envs
    rng, her_rng = np.random.default_rng(cfg.seed), np.random.default_rng(cfg.seed + 7)  # actions, HER goals
    st = {"step": 0, "updates": 0, "episodes": 0, "resets": 0, "credit": 0.0, "wall": 0.0, "finished": False}
    command = {"argv": argv if argv is not None else sys.argv, "machine": machine_info(), "code": code_version(),
               "precision": precision_info(tr.bf16, cfg.device),  # argv.json's record of this command
               # how fast this guest was as the command began (and, added at the end, as it finished)
               **({"guest_gflop_s": bench_matmul(repeats=3)["gflop_per_s"]} if tr.guest_reading else {}),
               **({"teacher": teacher.source} if teacher is not None else {})}
    if ck is not None:
        st = {"resets": ck["state"]["episodes"], **ck["state"], "finished": False}
        load_weights(agent, ck, ckpt_path)
        for name in ("opt_wm", "opt_actor", "opt_critic"):
            getattr(agent, name).load_state_dict(ck[name])
        replay.load_state_dict(ck["replay"])
        rng.bit_generator.state = ck["rng"]["numpy"]
        if "her" in ck["rng"]:  # (checkpoints from before it was saved resume with a fresh HER stream)
            her_rng.bit_generator.state = ck["rng"]["her"]
        torch.set_rng_state(ck["rng"]["torch"])
        mpath = rd / "metrics.jsonl"  # rows logged after the checkpoint are redone from here
        kept = [l for l, row in read_jsonl(mpath, cut_tail=True) if row["step"] <= st["step"]] if mpath.exists() else []
        write_text_atomic(mpath, "".join(l + "\n" for l in kept))
        # the run describes itself: config.yaml is what it now runs under (only resume-free keys can differ),
        # argv.json keeps the first command and adds each resuming one
        write_text_atomic(rd / "config.yaml", cfg_yaml)
        try:
            meta = json.loads((rd / "argv.json").read_text())
        except (OSError, ValueError):  # missing or unreadable: the resuming command still gets recorded
            meta = {}
        meta.setdefault("resumed", []).append({**command, "at_env_step": st["step"]})
        write_text_atomic(rd / "argv.json", json.dumps(meta, indent=2))
        print(f"{label}: resuming from {ckpt_path} at env step {st['step']}, update {st['updates']}")
    else:
        (rd / "config.yaml").write_text(cfg_yaml)
        meta = command
        (rd / "argv.json").write_text(json.dumps(meta, indent=2))
        (rd / "metrics.jsonl").write_text("")
        if teacher is not None and mc.init_from_teacher:  # ablation: start from the teacher's world model,
            sd = {k: v for k, v in teacher.wm.state_dict().items() if not k.startswith("reward.")}
            agent.wm.load_state_dict(sd, strict=False)  # except the reward head (dense vs sparse)
    agent.attach_teacher(teacher if (mc.distill or mc.policy_distill) else None)

    last_ckpt = [time.time()]

    def checkpoint() -> None:
        last_ckpt[0] = time.time()
        save_checkpoint(ckpt_path, {
            "format": CKPT_FORMAT, "config": cfg_yaml, "state": dict(st), "latent": latent_shapes(cfg),
            "agent": agent.state_dict(), "opt_wm": agent.opt_wm.state_dict(),
            "opt_actor": agent.opt_actor.state_dict(), "opt_critic": agent.opt_critic.state_dict(),
            "replay": replay.state_dict(), "rng": {"numpy": rng.bit_generator.state, "her": her_rng.bit_generator.state,
                                        "torch": torch.get_rng_state()}})

    def log(row: dict) -> None:
        with open(rd / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")

    base_batch, k_plus_1, per_update = batch_plan(cfg)
    prog = Progress(label, tr.env_steps, st["step"], tr.prefill)
    u0, t_start, wall0 = st["updates"], time.time(), st["wall"]
    sums: dict[str, float] = {}
    n_sums, recent = 0, []
    obs, pstate, ep_ret = [None] * tr.envs, None, [0.0] * tr.envs
    infos = [None] * tr.envs  # each env's last info: what a scripted driver reads
    n_script = tr.scripted_envs if mc.demos else 0
    crossed = lambda every, before: st["step"] // every > before // every or st["step"] >= tr.env_steps
    with stop_at_round_end() as asked:  # a Ctrl-C or a scheduler's SIGTERM stops after a checkpoint
        while st["step"] < tr.env_steps:
            first = np.zeros(tr.envs, bool)
            for k, env in enumerate(envs):
                if obs[k] is None:
                    obs[k], infos[k] = env.reset(seed=cfg.seed * 100_003 + st["resets"])
                    st["resets"] += 1
                    ep_ret[k], first[k] = 0.0, True
                    replay.add_step(obs[k], infos[k], first=True, stream=k)
            if st["step"] < tr.prefill:
                acts = rng.integers(N_ACTIONS, size=tr.envs)
            else:
                if prog.phase != "train":
                    prog.start_phase("train", st["step"], st["updates"])
                acts, pstate = agent.act(stack_obs(obs), pstate, first)
            if n_script:  # the scripted driver's actions replace the agent's there (and in its filter's prev action)
                noise, random_acts = rng.random(n_script) < tr.scripted_eps, rng.integers(N_ACTIONS, size=n_script)
                for k in range(n_script):
                    acts[k] = random_acts[k] if noise[k] else scripted_action(cfg.task, infos[k], cfg.env.lane_width)
                if pstate is not None:
                    pstate = (*pstate[:2], F.one_hot(torch.as_tensor(acts, device=agent.device), N_ACTIONS).float())
            before = st["step"]
            for k, env in enumerate(envs[:tr.env_steps - st["step"]]):  # the last round may step fewer envs
                o, r, term, trunc, info = env.step(int(acts[k]))
                st["step"] += 1
                ep_ret[k] += r
                replay.add_step(o, info, int(acts[k]), r, terminal=term, stream=k)
                obs[k], infos[k] = o, info
                if term or trunc:
                    st["episodes"] += 1
                    if k >= n_script:  # the agent's own episodes only
                        recent = (recent + [(ep_ret[k], float(info["success"]))])[-20:]
                    obs[k] = None
            st["credit"] += max(0, st["step"] - max(before, tr.prefill)) * tr.train_ratio / per_update
            while st["credit"] >= 1.0:
                seq, starts, weights = replay.sample(base_batch, tr.seq_len, tr.terminal_frac, tr.reward_frac,
                                                     tr.unbias_heads)
                if mc.her:
                    seq, used, free = her_batch(seq, cfg.her.k, cfg.her.horizon or None, her_rng, cfg.env,
                                                cfg.her.min_goal_dist, cfg.her.mask_after_success)
                    weights = np.repeat(weights, k_plus_1)
                events = batch_events(seq)
                lr = actor_lr(tr, st["step"])
                for g in agent.opt_actor.param_groups:
                    g["lr"] = lr
                logs, seq_loss = agent.update(seq, weights if tr.prioritized else None,
                                              where=f"update {st['updates'] + 1} of {ckpt_path.parent}")
                logs.update(events)
                logs["ac/lr"] = lr
                if mc.her:
                    logs["her/used"] = used  # copies not masked out by her.min_goal_dist
                    logs["her/free"] = free  # of those, relabelled successes a car standing still would also get
                replay.update_priorities(starts, seq_loss[::k_plus_1])
                st["credit"] -= 1.0
                st["updates"] += 1
                for k, v in logs.items():
                    sums[k] = sums.get(k, 0.0) + v
                n_sums += 1
                if st["updates"] % tr.ckpt_every == 0 or time.time() - last_ckpt[0] > 60 * tr.ckpt_minutes:
                    st["wall"] = wall0 + time.time() - t_start
                    checkpoint()
            if crossed(tr.log_every, before):
                st["wall"] = wall0 + time.time() - t_start
                row = {"step": st["step"], "updates": st["updates"], "episodes": st["episodes"],
                       "wall_s": round(st["wall"], 1),
                       **{k: v / max(n_sums, 1) for k, v in sums.items()}}
                if recent:
                    row["train/return"] = float(np.mean([x[0] for x in recent]))
                    row["train/success"] = 100.0 * float(np.mean([x[1] for x in recent]))
                log(row)
                sums, n_sums = {}, 0
            if crossed(tr.eval_every, before):
                ev = aggregate(policy_episodes(agent, cfg, "train", tr.eval_episodes, seed=10_000 + st["step"],
                                               greedy=False))
                log({"step": st["step"], "updates": st["updates"], "wall_s": round(wall0 + time.time() - t_start, 1),
                     **{f"eval/{k}": v for k, v in ev.items()}})
                if tr.keep_best and (st.get("best_return") is None or ev["return"] > st["best_return"]):
                    st["best_return"], st["best_step"] = ev["return"], st["step"]
                    # best.pt first, then checkpoint.pt records it: a kill between the two redoes this evaluation
                    save_checkpoint(rd / "best.pt", {"format": CKPT_FORMAT, "config": cfg_yaml, "state": dict(st),
                                                     "latent": latent_shapes(cfg), "agent": agent.state_dict()})
                    st["wall"] = wall0 + time.time() - t_start
                    checkpoint()
                prog.start_phase(prog.phase, st["step"], st["updates"])  # the eval's time is not the phase's rate
            if asked or time.time() - last_ckpt[0] > 60 * tr.ckpt_minutes:  # also during prefill and between updates
                st["wall"] = wall0 + time.time() - t_start
                checkpoint()
            if asked:  # a SIGINT / SIGTERM came during this round: its work is in the checkpoint just written
                prog.close()
                print(f"{label}: stopped by {asked[0]} at env step {st['step']}, update {st['updates']}; "
                      f"checkpoint written to {ckpt_path}")
                raise KeyboardInterrupt
            last = (f"ret {recent[-1][0]:.0f} | succ(20) {100 * np.mean([x[1] for x in recent]):.0f}%" if recent
                    else "no episode yet")
            prog.show(st["step"], st["updates"], u0, ("prefill | " if st["step"] < tr.prefill else "") + last)
    prog.show(st["step"], st["updates"], u0, "done", force=True)
    prog.close()
    st["wall"], st["finished"] = wall0 + time.time() - t_start, True
    checkpoint()
    if tr.guest_reading:  # the guest's speed as this command ended, beside its reading at the start (meta: argv.json)
        (meta["resumed"][-1] if meta.get("resumed") else meta)["guest_gflop_s_end"] = bench_matmul(repeats=3)["gflop_per_s"]
        write_text_atomic(rd / "argv.json", json.dumps(meta, indent=2))
    print(f"{label}: finished {st['step']} env steps, {st['updates']} updates in {st['wall']:.0f}s -> {rd}")
    return rd


# =====================================================================================================
# Evaluation and report: deterministic episodes over every route of a split, the paper's metrics,
# mean +- std across seeds, and tables laid out like the paper's Tables I-IV.
# =====================================================================================================

SPLIT_NAMES = {"train": "seen", "test": "unseen"}
LANE_METRICS = ("success", "coll_per_km", "lane_inv_per_km", "off_centre")
OVERTAKE_METRICS = ("success", "overtaken", "exceed", "coll_per_km", "lane_inv_per_km", "off_centre")
METRIC_NAMES = {"success": "Success [%]", "overtaken": "Overtaken [%]", "exceed": "Exceed [%]",
                "coll_per_km": "Coll./km", "lane_inv_per_km": "Lane inv./km", "off_centre": "Off-centre [m]"}
METHOD_NAMES = {"dense": "Dense", "sparse": "Sparse", "sparse_her": "Sparse + HER", "sparse_d_her": "Sparse + D + HER",
                "sparse_d_code": "Sparse + D (released code)",
                "sparse_d": "Sparse + D (ours)", "sparse_init": "Sparse + teacher init", "sparse_pd": "Sparse + policy distill."}
# The paper's Tables I-IV: PAPER[task][method][seen|unseen][metric] = (mean, std). Empty where not reported.
_P = lambda *xs: tuple(zip(xs[0::2], xs[1::2]))
PAPER = {
    "lane": {m: {"seen": dict(zip(LANE_METRICS, s)), "unseen": dict(zip(LANE_METRICS, u))} for m, s, u in [
        ("dense", _P(69.51, 4.99, 2.61, 3.69, 25.64, 2.42, 0.079, 0.003), _P(40.30, 1.96, 10.0, 0.13, 68.76, 40.71, 0.82, 0.02)),
        ("sparse", _P(0.0, 0.0, 25.00, 1.66, 248.17, 3.58, 0.293, 0.031), _P(1.17, 1.65, 22.94, 2.72, 225.58, 8.14, 0.970, 0.061)),
        ("sparse_her", _P(66.34, 3.12, 0.48, 0.60, 158.94, 2.90, 0.392, 0.006), _P(45.52, 2.05, 16.87, 1.42, 168.40, 3.66, 0.706, 0.009)),
        ("sparse_d_her", _P(0.0, 0.0, 26.44, 2.67, 280.26, 25.66, 0.261, 0.021), _P(1.68, 1.41, 17.33, 4.07, 188.49, 33.70, 0.836, 0.088)),
        ("sparse_d", _P(92.48, 3.83, 0.41, 0.33, 27.72, 1.36, 0.071, 0.001), _P(49.52, 1.40, 9.68, 0.39, 68.97, 40.93, 0.736, 0.014)),
    ]},
    "overtake": {m: {"seen": dict(zip(("success", "overtaken", "coll_per_km", "lane_inv_per_km"), s)),
                     "unseen": dict(zip(OVERTAKE_METRICS, u))} for m, s, u in [
        ("dense", _P(95.29, 1.03, 71.24, 0.43, 2.93, 0.53, 126.33, 1.47), _P(0.23, 0.22, 0.68, 0.25, 8.25, 0.26, 28.49, 1.64, 387.84, 13.10, 0.630, 0.004)),
        ("sparse", _P(0.0, 0.0, 0.0, 0.0, 36.11, 0.47, 170.26, 6.33), _P(0.0, 0.0, 0.0, 0.0, 11.83, 1.95, 25.67, 0.55, 191.55, 12.34, 0.407, 0.003)),
        ("sparse_her", _P(1.06, 0.55, 13.30, 1.44, 16.98, 1.67, 299.55, 1.32), _P(0.34, 0.24, 0.17, 0.24, 44.61, 0.60, 20.51, 0.64, 517.44, 8.40, 0.657, 0.003)),
        ("sparse_d_her", _P(0.0, 0.0, 0.0, 0.0, 79.88, 0.37, 207.94, 7.41), _P(0.0, 0.0, 0.37, 0.26, 34.76, 4.12, 40.14, 3.43, 277.23, 17.29, 0.558, 0.009)),
        ("sparse_d", _P(93.15, 0.43, 93.28, 0.48, 6.09, 0.42, 117.29, 0.23), _P(6.17, 0.85, 11.03, 0.79, 19.63, 0.35, 27.31, 0.47, 304.65, 0.86, 0.498, 0.002)),
    ]},
}


def load_agent(run: str | Path) -> tuple[Agent, Config, dict]:
    """The run's agent (agent_file: best.pt where train.keep_best kept one), its config and its checkpoint."""
    path = agent_file(run)
    ck = load_checkpoint(path)
    cfg = config_from_checkpoint(ck)
    cfg.device = cfg.device if torch.cuda.is_available() else "cpu"  # a GPU run evaluates on a CPU too
    agent = Agent(cfg)
    load_weights(agent, ck, path)
    agent.eval()
    return agent, cfg, ck


def evaluate(run_dir: str | Path, split: str = "both", episodes: int | None = None, seed: int = 0,
             per_route: int | None = None, progress: bool = False) -> dict:
    """Episodes over every route of the split(s), each route `per_route` times (default: the run's
    train.eval_per_route) or `episodes` in all, with the sampled policy (the headline: the paper's metrics in
    `aggregate`, per route in `routes`) and again with the greedy one (`aggregate.greedy_success`, episodes
    in `greedy_episodes`). The authors' agent samples its actions in evaluation too (policy(mode="eval") ->
    .sample()), and the argmax of a 10-way joint action is often a zero-throttle action while most of the mass
    drives, so the greedy numbers understate a trained actor and turn a near-uniform one into one arbitrary
    fixed action. The agent is the run's (agent_file: best.pt where train.keep_best kept one). Writes
    run_dir/eval.json; progress=True shows a progress line over all its episodes (minutes at the cpu preset)."""
    check_choice("split", split, SPLITS + ("both",))
    for name, n in (("episodes", episodes), ("per_route", per_route)):
        if n is not None:
            check_at_least(f"evaluation {name}", n)
    check_at_least("evaluation seed", seed, 0)
    rd = resolve(run_dir)
    agent, cfg, ck = load_agent(rd)
    kept = agent_file(rd)  # the file load_agent read; the run's own progress is checkpoint.pt's
    run_state = run_progress(kept, ck)
    if run_state is None:  # a best.pt alone: the evaluation reports its run's progress, which only checkpoint.pt holds
        raise RpwdError(f"no checkpoint at {rd / 'checkpoint.pt'}")
    per_route = cfg.train.eval_per_route if per_route is None else per_route
    torch.manual_seed(seed)
    result = {"run": str(rd), "task": cfg.task, "method": cfg.method, "seed": cfg.seed, "env_steps": run_state["step"],
              "finished": run_state["finished"], "agent": kept.name, "agent_step": ck["state"]["step"],
              "eval_seed": seed, "per_route": per_route,
              "success_rule": success_rule(cfg.task, cfg.env), "splits": {}}
    splits = SPLITS if split == "both" else (split,)
    counts = {sp: episodes if episodes is not None else per_route * len(make_routes(cfg.task, sp, cfg.env.lane_width))
              for sp in splits}
    prog = Progress(f"eval {cfg.method} {cfg.task} seed{cfg.seed}", 2 * sum(counts.values()), 0,
                    unit="episodes") if progress else None
    if prog:
        prog.start_phase("eval", 0, 0)  # sampled and greedy episodes of every split: no prefill
    done = [0]

    def tick(what: str) -> Callable[[], None] | None:
        def on_episode() -> None:
            done[0] += 1
            prog.show(done[0], None, 0, what, force=done[0] == prog.total)
        return on_episode if prog else None

    for sp in splits:
        n = counts[sp]
        eps = policy_episodes(agent, cfg, sp, n, seed=seed, greedy=False, on_episode=tick(f"{sp} sampled"))
        greedy = policy_episodes(agent, cfg, sp, n, seed=seed, greedy=True, on_episode=tick(f"{sp} greedy"))
        routes = {}
        for e in eps:
            routes.setdefault(e["route"], []).append(e)
        agg = {**aggregate(eps), "greedy_success": aggregate(greedy)["success"]}
        result["splits"][sp] = {"aggregate": agg, "routes": {r: aggregate(v) for r, v in routes.items()},
                                "episodes": eps, "greedy_episodes": greedy}
    if prog:
        prog.close()
    write_text_atomic(rd / "eval.json", json.dumps(result, indent=2))
    return result


def write_video(run_dir: str | Path, split: str = "train", route: int = 0, seed: int = 0) -> Path:
    """One greedy episode: real BEV frames beside the world model's reconstruction from the posterior."""
    rd = resolve(run_dir)
    agent, cfg, _ = load_agent(rd)
    env = make_env(cfg.task, split, cfg.method_cfg.reward, **dataclasses.asdict(cfg.env))
    obs, info = env.reset(seed=seed, options={"route": route})
    state, frames, done = None, [], False
    while not done:
        a, state = agent.policy_step(obs, state, greedy=True)
        with torch.no_grad():
            recon, _ = agent.decode(feat_of(state[0], state[1]))
        rec = image_output(recon)[0]
        frames.append(np.concatenate([obs["bev"].transpose(1, 2, 0), np.full((rec.shape[0], 2, 3), 255, np.uint8), rec], 1))
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    path = rd / f"video_{split}_{route}.mp4"
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w * 4, h * 4))
    for f in frames:
        vw.write(cv2.cvtColor(cv2.resize(f, (w * 4, h * 4), interpolation=cv2.INTER_NEAREST), cv2.COLOR_RGB2BGR))
    vw.release()
    return path


@torch.no_grad()
def open_loop(agent: Agent, episode: dict, context: int = 5, horizon: int = 15) -> dict:
    """Posterior reconstructions of an episode's first `context` frames, then the prior imagined
    open-loop for `horizon` more steps under the actions actually taken: rows of (H, W, 3) uint8 frames
    `real`, `recon` (context steps from the posterior, then imagined) for plotting side by side.
    episode: {"frames": [(3, H, W) uint8], "actions": [a_0, ...], "obs": [obs dicts]} as run_episode gives."""
    n = min(context + horizon, len(episode["obs"]))
    obs = episode["obs"][:n]
    size, want = obs[0]["bev"].shape[-1], agent.cfg.env.bev_size
    if size != want:
        raise RpwdError(f"the episode's BEV is {size} px but the agent sees {want} px; make its env with the run's "
                        f"env config: make_env(task, split, reward, **vars(cfg.env)) with cfg from load_agent")
    seq = {"bev": np.stack([o["bev"] for o in obs])[None], "flags": np.stack([o["flags"] for o in obs])[None],
           "goal": np.stack([o["goal"] for o in obs])[None], "action": np.array([[0] + list(episode["actions"][:n - 1])]),
           "is_first": np.eye(1, n, dtype=bool), "reward": np.zeros((1, n), np.float32)}
    b = agent.to_tensors(seq)
    lat = agent.observe({k: v[:, :context] for k, v in b.items()})
    deter, stoch = lat["deter"][:, -1], lat["stoch"][:, -1]
    feats = [feat_of(lat["deter"][0], lat["stoch"][0])]
    for t in range(context, n):
        deter, prior = agent.wm.rssm.img_step(deter, stoch, F.one_hot(b["action"][:, t], N_ACTIONS).float())
        stoch = agent.wm.rssm.sample(prior)
        feats.append(feat_of(deter, stoch))
    img, _ = agent.decode(torch.cat(feats))
    return {"real": seq["bev"][0].transpose(0, 2, 3, 1), "recon": image_output(img), "context": context}


def metrics_rows(run_dir: str | Path, key: str | None = None) -> list[dict]:
    """A run's metrics.jsonl rows, or only those that log `key` (e.g. "eval/success", "train/success")."""
    rd = resolve(run_dir)
    path = rd / "metrics.jsonl"
    if not path.exists():
        raise RpwdError(f"{rd} is not a run directory (no metrics.jsonl)")
    rows = [r for _, r in read_jsonl(path)]
    return rows if key is None else [r for r in rows if key in r]


def _run_record(run_dir: Path) -> dict:
    """What compare_runs reads of a run directory or a committed record of one (results/runs/: no checkpoint)."""
    if not (run_dir / "metrics.jsonl").exists() or not (run_dir / "config.yaml").exists():
        raise RpwdError(f"{run_dir} is not a run directory (no metrics.jsonl or config.yaml)")
    read = lambda name: read_json(run_dir / name) if (run_dir / name).exists() else None
    try:
        rec = {"config": yaml.safe_load((run_dir / "config.yaml").read_text()), "rows": metrics_rows(run_dir),
               "argv": read("argv.json") or {}, "eval": read("eval.json")}
    except yaml.YAMLError as e:  # (the JSON files and metrics rows name their own bad line)
        raise RpwdError(f"{run_dir} holds an unreadable record ({type(e).__name__}: {str(e).splitlines()[0]})")
    if not isinstance(rec["config"], dict) or rec["config"].get("method") not in METHODS:
        raise RpwdError(f"{run_dir}/config.yaml is not a run's resolved config")
    return rec


def compare_runs(run: str | Path, against: str | Path, rtol: float = 0.0) -> dict:
    """Does `run` reproduce `against` (a committed record in results/runs/, say)? Every value metrics.jsonl logs but
    the wall clock, row by row, and every value of both eval.json files but the run's path. The kit's claim is
    bit-equality under one seed on one kind of CPU: other threads or another CPU's kernels change the reduction
    order, and bf16 against fp32 is another draw, so both machines come back beside the answer. Numbers within
    `rtol` of each other (relative) count as equal; either way the largest relative difference and the keys that
    differ come back, so last-bit rounding (the env's float64 sums on another CPU, say) reads apart from a run
    that went another way."""
    if not rtol >= 0:  # (so a NaN fails too)
        raise RpwdError(f"--rtol must be a relative difference >= 0, got {rtol}")
    a, b = _run_record(resolve(run)), _run_record(resolve(against))
    # knobs that touch no value compared: where files go, when checkpoints are written, and the guest's speed
    # reading (its own RNG stream, into argv.json only)
    ignore = ({"out", "teacher", "train.ckpt_every", "train.ckpt_minutes", "train.guest_reading"}
              | OTHER_TASK_KEYS[b["config"]["task"]] | unread_method_keys(METHODS[b["config"]["method"]]))
    machine = lambda argv: machine_label(argv) + f", torch {argv.get('machine', {}).get('torch', '?')}"
    res = {"config_diff": config_diff(flatten(b["config"]), flatten(a["config"]), ignore),
           "rows": [len(a["rows"]), len(b["rows"])], "values": 0, "differ": 0, "first": None, "eval": False,
           "machines": [machine(a["argv"]), machine(b["argv"])], "max_rel": 0.0, "max_rel_at": None, "keys": set()}
    pairs = [(f"env step {ra.get('step')}", ra, rb) for ra, rb in zip(a["rows"], b["rows"])]
    if a["eval"] is not None and b["eval"] is not None:
        # episode by episode: a difference is named by its split, list, episode index and value
        pairs.append(("eval.json", flatten(a["eval"], lists=True), flatten(b["eval"], lists=True)))
        res["eval"] = True
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    for where, ra, rb in pairs:
        for k in sorted((set(ra) | set(rb)) - {"wall_s", "run"}):
            res["values"] += 1
            x, y = ra.get(k), rb.get(k)
            if x == y:
                continue
            rel = abs(x - y) / max(abs(x), abs(y)) if number(x) and number(y) else math.inf
            rel = math.inf if math.isnan(rel) else rel  # a NaN on either side is no rounding
            if rel > res["max_rel"]:  # rel > 0: x != y
                res["max_rel"], res["max_rel_at"] = rel, f"{where}, {k}"
            if rel > rtol:
                res["differ"] += 1
                res["first"] = res["first"] or f"{where}, {k}: {x} against {y}"
                res["keys"].add(re.sub(r"\.\d+\.", ".*.", k))  # eval.json's episodes by list, not index
    res["keys"] = sorted(res["keys"])
    res["same"] = res["differ"] == 0 and res["rows"][0] == res["rows"][1] and not res["config_diff"]
    return res


def plot_run(run_dir: str | Path) -> Path:
    """run_dir/curves.png: eval success and episode return against env steps and wall clock."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rd = resolve(run_dir)
    rows = metrics_rows(rd)
    ev = [r for r in rows if "eval/success" in r]
    tr = [r for r in rows if "train/return" in r]
    dist = [r for r in rows if "distill/post_deter" in r]
    fig, axes = plt.subplots(3 if dist else 2, 2, figsize=(9, 8 if dist else 5.5))
    for col, x in enumerate(("step", "wall_s")):
        axes[0, col].plot([r[x] / (60 if x == "wall_s" else 1) for r in ev], [r["eval/success"] for r in ev], marker="o")
        axes[0, col].set(ylabel="eval success, seen routes [%]", ylim=(-5, 105))
        axes[1, col].plot([r[x] / (60 if x == "wall_s" else 1) for r in tr], [r["train/return"] for r in tr], label="train (last 20 ep.)")
        axes[1, col].plot([r[x] / (60 if x == "wall_s" else 1) for r in ev], [r["eval/return"] for r in ev], marker="o", label="eval")
        axes[1, col].set(ylabel="episode return", xlabel="env steps" if x == "step" else "wall clock [min]")
    axes[1, 0].legend(fontsize=7)
    if dist:  # the student's latent-alignment terms; sparse_d_code's imagination terms beside them
        code = [r for r in rows if "distill/imag_reward" in r]
        align = ("post_deter", "post_stoch", "prior_deter", "prior_stoch")
        right = ((code, ("imag_reward", "imag_next_kl", "imag_next_deter", "pair"), "step", "released code's terms")
                 if code else (dist, align, "wall_s", "latent alignment"))
        for ax, (src, keys, x, title) in zip(axes[2], [(dist, align, "step", "latent alignment"), right]):
            for k in keys:
                ax.plot([r[x] / (60 if x == "wall_s" else 1) for r in src], [r["distill/" + k] for r in src], label=k)
            ax.set(yscale="log", ylabel="distillation term", title=title,
                   xlabel="env steps" if x == "step" else "wall clock [min]")
            ax.legend(fontsize=7)
    cfg = yaml.safe_load((rd / "config.yaml").read_text())
    fig.suptitle(f"{cfg['method']} on {cfg['task']} ({cfg['preset']} preset, seed {cfg['seed']})")
    fig.tight_layout()
    fig.savefig(rd / "curves.png", dpi=110)
    plt.close(fig)
    return rd / "curves.png"


def mean_std(xs) -> dict:
    xs = [float(x) for x in xs]
    return {"mean": float(np.mean(xs)), "std": float(np.std(xs))}


def train_windows(run_dir: Path) -> list[dict]:
    """The metrics.jsonl rows that log a training window (train/success over the last 20 episodes)."""
    return metrics_rows(run_dir, "train/success")


def void_reason(run_dir: str | Path) -> str | None:
    """Why an evaluated run says nothing about its method, or None. A sparse-reward run whose training
    episodes never met the goal (train/success 0 in every logged window) compares an actor that never saw its
    reward: the budget or the task was wrong for it, so its cell is void, not a finding."""
    rd = resolve(run_dir)
    method = rd.parent.name  # runs/<task>/<method>/seed<N>
    if method not in METHODS or METHODS[method].reward != "sparse" or not (rd / "metrics.jsonl").exists():
        return None
    wins = [r["train/success"] for r in train_windows(rd)]
    if wins and max(wins) == 0:
        return f"never met its goal in training (train/success 0 in all {len(wins)} logged windows)"
    return None


def eval_files(runs: str | Path) -> list[Path]:
    """Every <task>/<method>/seed*/eval.json under `runs`, and, beside a report's records (<results>/runs), under
    the void ones it kept apart (<results>/void), so a report of its own records counts every run the first did."""
    runs = resolve(runs)
    void = runs.parent / "void"
    roots = [runs] + ([void] if runs.name == "runs" and void.is_dir() else [])
    return [ev for root in roots for ev in root.glob("*/*/seed*/eval.json")]


def evaluated_runs(runs: str | Path) -> tuple[list[Path], dict[Path, str]]:
    """Run dirs with an eval.json (eval_files): (the valid ones, {void one: reason})."""
    valid, void = [], {}
    for ev in sorted(eval_files(runs)):
        why = void_reason(ev.parent)
        if why:
            void[ev.parent] = why
        else:
            valid.append(ev.parent)
    return valid, void


def void_markdown(void: dict[Path, str]) -> str:
    if not void:
        return ""
    out = ["### Void runs (not in the tables, summary or plots; their training time is in the wall clock)\n"]
    out += [f"- {rd.parts[-3]} / {METHOD_NAMES.get(rd.parts[-2], rd.parts[-2])} / {rd.parts[-1]}: {why}"
            for rd, why in void.items()]
    return "\n".join(out) + "\n"


def summarize(runs: str | Path, valid: list[Path] | None = None) -> dict:
    """summary[task][method][seen|unseen][metric] = {mean, std} across seeds, with n_seeds per split. Void
    runs (void_reason) are left out; valid: evaluated_runs(runs)[0] if already made."""
    summary: dict = {}
    for path in (rd / "eval.json" for rd in (evaluated_runs(runs)[0] if valid is None else valid)):
        ev = read_json(path)
        for sp, block in ev["splits"].items():
            node = summary.setdefault(ev["task"], {}).setdefault(ev["method"], {}).setdefault(SPLIT_NAMES[sp], {})
            node.setdefault("_seeds", []).append(block["aggregate"])
    for task in summary.values():
        for method in task.values():
            for sp, node in method.items():
                rows = node.pop("_seeds")
                node.update({k: mean_std([r[k] for r in rows]) for k in rows[0] if k not in ("episodes",)
                             and all(k in r for r in rows)})
                node["n_seeds"] = len(rows)
    return summary


def per_seed_markdown(valid: list[Path], title: str, cell) -> str:
    """A task x method table with a column per seed, cell(run_dir, eval_json) -> str in each. Three seeds are
    the whole sample here, so a reading quotes them one by one, not only their mean."""
    cells: dict = {}
    for rd in valid:
        ev = read_json(rd / "eval.json")
        cells.setdefault((ev["task"], ev["method"]), {})[ev["seed"]] = cell(rd, ev)
    seeds = sorted({s for c in cells.values() for s in c})
    out = [f"### {title}\n", "| Task | Method | " + " | ".join(f"seed {s}" for s in seeds) + " |",
           "|---|---|" + "---|" * len(seeds)]
    for task in sorted({task for task, _ in cells}):
        for m in (m for m in METHOD_NAMES if (task, m) in cells):  # the method order of the tables above
            out.append(f"| {task} | {METHOD_NAMES[m]} | " + " | ".join(cells[task, m].get(s, "–") for s in seeds) + " |")
    return "\n".join(out) + "\n"


def seed_markdown(valid: list[Path]) -> str:
    """Every seed on its own: sampled success seen / unseen, the greedy policy's in brackets, overtaken seen /
    unseen on overtake, and the first logged env step whose training window met the goal."""
    def cell(rd: Path, ev: dict) -> str:
        a = {sp: b["aggregate"] for sp, b in ev["splits"].items()}
        first = next((r["step"] for r in train_windows(rd) if r["train/success"] > 0), None)
        return (f"{a['train']['success']:.1f} / {a['test']['success']:.1f} "
                f"({a['train']['greedy_success']:.1f} / {a['test']['greedy_success']:.1f}), "
                + (f"overtaken {a['train']['overtaken']:.1f} / {a['test']['overtaken']:.1f}, " if "overtaken" in a["train"] else "")
                + (f"goal from {first}" if first is not None else "goal never met"))
    return per_seed_markdown(valid, "Per seed: sampled success seen / unseen % (greedy in brackets), overtaken seen / "
                             "unseen %, first training window with a success", cell)


def actor_markdown(valid: list[Path]) -> str:
    """Every seed's actor at the end of training: its entropy (mean of the last 5 logged rows; a uniform
    actor has ln |A|), the largest return scale S of any logged row, and the sampled success of each training
    evaluation. The actor's advantages are divided by max(1, S): where the imagined returns never span 1 (S at
    its floor) they go in unnormalised, and a near-uniform actor's success rests on small logit margins that any
    update can move."""
    def cell(rd: Path, ev: dict) -> str:
        rows = metrics_rows(rd)
        ac = [r for r in rows if "ac/entropy" in r]
        evals = ", ".join(f"{r['eval/success']:.0f}" for r in rows if "eval/success" in r) or "none"
        if not ac:
            return f"no update logged; evaluations {evals}"
        last = ac[-5:]
        ent = sum(r["ac/entropy"] for r in last) / len(last)
        return f"{ent:.2f}, S ≤ {max(r.get('ac/return_scale', 1.0) for r in ac):.2f}; evaluations {evals}"
    uniform = math.log(N_ACTIONS)
    return per_seed_markdown(valid, f"The actor at the end of training, per seed: entropy [nats] (uniform: {uniform:.2f}), "
                             "largest return scale S, sampled success % of each training evaluation", cell)


def _num(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 10 else f"{x:.2g}"


def world_model_markdown(valid: list[Path]) -> str:
    """What every seed's models know at the end, from its final evaluation's sampled seen episodes (env reward
    units): on the steps that ended an episode by a crash or the goal, the reward head's mean prediction against
    the mean reward that came and the continuation head's (0 seen there), and on the crashes the collision flag
    decoded from the latent (1 observed; records from before it was measured lack it); the critic's V(s0)
    against the discounted return it should match. A head that never learnt a sparse reward reads an ordinary step's ~0
    and a continuation near 1 there, and then imagination shows the actor neither the goal nor the crash."""
    def cell(rd: Path, ev: dict) -> str:
        a = ev["splits"]["train"]["aggregate"]
        critic = (f"V(s0) {_num(a['value_t0'])} (G {_num(a['disc_return'])})" if "value_t0" in a else "no critic logged")
        if "terminal_steps" not in a:
            return f"no terminal step; {critic}"
        crash = f", crash flag {a['crash_flag_pred']:.2f} (1)" if "crash_flag_pred" in a else ""
        return (f"r̂ {_num(a['terminal_reward_pred'])} (r {_num(a['terminal_reward_seen'])}), "
                f"ĉ {a['terminal_cont']:.3f}{crash}; {critic}")
    return per_seed_markdown(valid, "What the world model and critic know at the end, per seed (seen routes, sampled): at "
                             "the terminal steps the reward head r̂ against the reward r that came and the continuation ĉ "
                             "(0 came); the critic's V(s0) against the discounted return G", cell)


def _cell(d: dict | None, key: str, digits: int) -> str:
    if not d or key not in d:
        return "–"
    v = d[key]
    mean, std = (v["mean"], v["std"]) if isinstance(v, dict) else v
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_tables(summary: dict) -> str:
    """Tables I-IV of the paper with the kit's numbers, each cell 'kit | paper'."""
    digits = {"success": 2, "overtaken": 2, "exceed": 2, "coll_per_km": 2, "lane_inv_per_km": 2, "off_centre": 3}  # the paper's
    out = []
    layouts = [("lane", "I", "Lane following, unseen routes", [("unseen", m) for m in LANE_METRICS]),
               ("lane", "II", "Lane following, seen vs unseen routes", [(s, m) for m in LANE_METRICS for s in ("seen", "unseen")]),
               ("overtake", "III", "Overtaking, unseen routes", [("unseen", m) for m in OVERTAKE_METRICS]),
               ("overtake", "IV", "Overtaking, seen vs unseen routes",
                [(s, m) for m in ("success", "overtaken", "coll_per_km", "lane_inv_per_km") for s in ("seen", "unseen")])]
    for task, num, title, cols in layouts:
        methods = [m for m in METHOD_NAMES if m in summary.get(task, {}) or m in PAPER[task]]
        n = {m: summary.get(task, {}).get(m, {}).get("unseen", {}).get("n_seeds", 0) for m in methods}
        out.append(f"### Table {num}: {title} (kit | paper)\n")
        out.append("| Method | seeds | " + " | ".join(f"{METRIC_NAMES[m]} {s}" if len({c[0] for c in cols}) > 1 else METRIC_NAMES[m]
                                                 for s, m in cols) + " |")
        out.append("|---|---|" + "---|" * len(cols))
        for m in methods:
            kit, paper = summary.get(task, {}).get(m, {}), PAPER[task].get(m, {})
            cells = [f"{_cell(kit.get(s), k, digits[k])} \\| {_cell(paper.get(s), k, digits[k])}" for s, k in cols]
            out.append(f"| {METHOD_NAMES[m]} | {n[m]} | " + " | ".join(cells) + " |")
        out.append("")
    out += ["### Sampled and greedy-policy success (kit only; the tables above are the sampled policy's)\n",
            "| Task | Method | seeds | sampled seen | greedy seen | sampled unseen | greedy unseen |", "|---|---|---|---|---|---|---|"]
    for task, methods in summary.items():
        for m in (m for m in METHOD_NAMES if m in methods):
            sp = methods[m]
            out.append(f"| {task} | {METHOD_NAMES[m]} | {sp.get('unseen', {}).get('n_seeds', 0)} | " + " | ".join(
                _cell(sp.get(s), k, 2) for s in ("seen", "unseen") for k in ("success", "greedy_success")) + " |")
    out.append("")
    return "\n".join(out)


def cpu_name(m: dict) -> str:
    """machine_info()'s CPU as a name: its model name and, where recorded, its CPUID family and model."""
    cpuid = f" (CPUID family {m['cpu_family']} model {m['cpu_model_id']})" if m.get("cpu_family") else ""
    return m.get("cpu_model", "unknown CPU") + cpuid


def machine_label(argv_json: dict) -> str:
    """One line naming the CPU a run timed on, whether it has bf16 units, the precision and threads it ran."""
    m, pr = argv_json.get("machine", {}), argv_json.get("precision", {})
    flags = m.get("cpu_bf16_flags") or []
    units = f"bf16 units ({', '.join(flags)})" if flags else "no bf16 units"
    return (f"{cpu_name(m)}, {units}, {'bf16' if pr.get('bf16') else 'fp32'}, "
            f"{m.get('torch_threads', '?')} torch thread(s)")


def train_wall_clock(runs: str | Path) -> tuple[dict, dict]:
    """wall[task][method] = {seed: training wall clock in s} of every evaluated run: the last `wall_s` of its
    metrics.jsonl (it includes any time the process was stopped, and not the evaluation); and
    machines[machine_label] = {"runs": runs timed on it, "gflop_s": the guest's matmul GFLOP/s each recorded as
    it began and finished (argv.json, every command of a resumed run), "unread": runs whose config turned the
    reading off (train.guest_reading)}."""
    wall: dict = {}
    machines: dict = {}
    order = {m: i for i, m in enumerate(METHOD_NAMES)}
    for ev in sorted(eval_files(runs), key=lambda p: (p.parts[-4], order.get(p.parts[-3], 99), p.parts[-2], p)):
        rows = metrics_rows(ev.parent, "wall_s")
        if rows:
            task, method, seed = ev.parts[-4], ev.parts[-3], ev.parts[-2]
            wall.setdefault(task, {}).setdefault(method, {})[seed] = max(r["wall_s"] for r in rows)
            argv = ev.parent / "argv.json"
            meta = read_json(argv) if argv.exists() else {}
            label = machine_label(meta) if meta else "unknown machine (no argv.json)"
            entry = machines.setdefault(label, {"runs": 0, "gflop_s": [], "unread": 0})
            entry["runs"] += 1
            conf = ev.parent / "config.yaml"
            entry["unread"] += conf.exists() and (yaml.safe_load(conf.read_text()) or {}).get("train", {}).get(
                "guest_reading") is False
            entry["gflop_s"] += [c[k] for c in [meta, *meta.get("resumed", [])]
                                 for k in ("guest_gflop_s", "guest_gflop_s_end") if k in c]
    return wall, machines


def matrix_hours(runs: str | Path) -> dict | None:
    """How long the matrix's cells took, from <runs>/matrix_log.jsonl (each cell's start and end, training and
    evaluation): the sum over cells, and the hours in which at least one cell ran, the union of their intervals
    (what a user waits: with --jobs 2 about half the sum; a stopped matrix's gaps are not counted). None without
    a log."""
    log = resolve(runs) / "matrix_log.jsonl"
    if not log.exists():
        return None
    rows = [row for _, row in read_jsonl(log)]
    busy, reached = 0.0, -math.inf  # the union of the [start, end]: in start order, each adds what lies past
    for start, end in sorted((r["start"], r["end"]) for r in rows):  # the furthest end so far
        busy += max(0.0, end - max(start, reached))
        reached = max(reached, end)
    return {"cells": len(rows), "sum_h": sum(r["end"] - r["start"] for r in rows) / 3600, "busy_h": busy / 3600,
            "jobs": sorted({r.get("jobs", 1) for r in rows})}


def wall_clock_table(wall: dict, machines: dict, log: dict | None = None) -> str:
    """Markdown: minutes per run (mean ± std over seeds) for each task x method, the hours of all runs, the
    machines they were timed on (a timing means little without its CPU) and, with the matrix's log
    (matrix_hours), the hours it ran."""
    out = ["### Training wall clock (min per run)\n", "| Task | Method | runs | min per run | total [h] |", "|---|---|---|---|---|"]
    for task, methods in wall.items():
        for m, seeds in methods.items():
            ms = mean_std([v / 60 for v in seeds.values()])
            out.append(f"| {task} | {METHOD_NAMES.get(m, m)} | {len(seeds)} | {ms['mean']:.1f} ± {ms['std']:.1f} | "
                       f"{sum(seeds.values()) / 3600:.2f} |")
    total = [v for methods in wall.values() for seeds in methods.values() for v in seeds.values()]
    out.append(f"\nAll {len(total)} runs: {sum(total) / 3600:.2f} h of training wall clock, timed on:\n")
    for label, m in machines.items():
        speed = (f"; the guest's fp32 matmul (2048², at the runs' threads) read {min(m['gflop_s']):.0f}–"
                 f"{max(m['gflop_s']):.0f} GFLOP/s as they began and ended" if m["gflop_s"] else
                 "; the guest's speed not read (train.guest_reading off)" if m["unread"] == m["runs"] else
                 "; the guest's speed not recorded (runs from before the kit recorded it)")
        out.append(f"- {label}: {m['runs']} run(s){speed}")
    if log:
        out.append(f"\nThe matrix's log (`matrix_log.jsonl`, training and evaluation): {log['cells']} cell run(s), "
                   f"{log['sum_h']:.2f} h summed over cells, {log['busy_h']:.2f} h with at least one cell running "
                   f"(--jobs {', '.join(map(str, log['jobs']))}).")
    return "\n".join(out) + "\n"


def plot_report(valid: list[Path], summary: dict, out: Path) -> list[Path]:
    """Learning curves (eval success vs env steps, band = std across seeds) and seen/unseen bars of the valid
    runs (evaluated_runs)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    paths = []
    for task in summary:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for method in summary[task]:
            curves = [{r["step"]: r["eval/success"] for r in metrics_rows(rd, "eval/success")}
                      for rd in valid if rd.parts[-3:-1] == (task, method)]
            steps = sorted(set.intersection(*[set(c) for c in curves])) if curves else []
            if not steps:
                continue
            ys = np.array([[c[s] for s in steps] for c in curves])
            ax.plot(steps, ys.mean(0), label=METHOD_NAMES.get(method, method))
            ax.fill_between(steps, ys.mean(0) - ys.std(0), ys.mean(0) + ys.std(0), alpha=0.2)
        ax.set(xlabel="env steps", ylabel="eval success on seen routes [%]", title=f"{task}: learning curves")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(out / f"curves_{task}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
        keys = ["success", "coll_per_km", "lane_inv_per_km"]
        fig, axes = plt.subplots(1, len(keys), figsize=(11, 3.2))
        methods = list(summary[task])
        for ax, key in zip(axes, keys):
            for j, sp in enumerate(("seen", "unseen")):
                vals = [summary[task][m].get(sp, {}).get(key, {"mean": 0, "std": 0}) for m in methods]
                ax.bar(np.arange(len(methods)) + 0.4 * j, [v["mean"] for v in vals], 0.4,
                       yerr=[v["std"] for v in vals], label=sp)
            ax.set_xticks(np.arange(len(methods)) + 0.2, [METHOD_NAMES.get(m, m) for m in methods], rotation=30,
                          ha="right", fontsize=7)
            ax.set_title(METRIC_NAMES[key])
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{task}: seen vs unseen")
        fig.tight_layout()
        paths.append(out / f"bars_{task}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def plot_headline(summary: dict, out: Path) -> Path:
    """out/headline.png: success on seen and unseen routes per method (mean and std over seeds, the number
    of seeds under each bar), one panel per task, with the paper's numbers as black ticks."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks = [t for t in TASKS if t in summary]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        methods = [m for m in METHOD_NAMES if m in summary[task]]
        x = np.arange(len(methods))
        for j, sp in enumerate(("seen", "unseen")):
            cells = [summary[task][m].get(sp, {}) for m in methods]
            mean = [c.get("success", {}).get("mean", 0.0) for c in cells]
            ax.bar(x + 0.4 * j - 0.2, mean, 0.4, yerr=[c.get("success", {}).get("std", 0.0) for c in cells],
                   label=f"kit, {sp}", color=("tab:blue", "tab:orange")[j])
            paper = [PAPER[task].get(m, {}).get(sp, {}).get("success") for m in methods]
            ax.scatter([xi + 0.4 * j - 0.2 for xi, p in zip(x, paper) if p], [p[0] for p in paper if p],
                       marker="_", s=300, color="k", label="paper" if j == 0 else None, zorder=3)
        seeds = [summary[task][m].get("seen", {}).get("n_seeds", 0) for m in methods]
        ax.set_xticks(x, [f"{METHOD_NAMES[m]}\n({n} seed{'s' * (n != 1)})" for m, n in zip(methods, seeds)],
                      rotation=30, ha="right", fontsize=7)
        ax.set(ylim=(0, 105), ylabel="success [%] (sampled policy)", title=task)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "headline.png", dpi=110)
    plt.close(fig)
    return out / "headline.png"


RUN_RECORD = ("config.yaml", "argv.json", "metrics.jsonl", "eval.json", "curves.png")  # no checkpoint


def report(runs: str | Path = "runs", out: str | Path = "results") -> dict:
    """summary.json, tables.md and plots in `out`, plus each evaluated run's record under out/runs/, small
    enough to commit."""
    runs, out = resolve(runs), resolve(out)
    valid, void = evaluated_runs(runs)
    summary = summarize(runs, valid)
    if not summary:
        raise RpwdError(f"every evaluated run under {runs} is void ({len(void)}: never met its goal in training)" if void
                        else f"no eval.json under {runs}/<task>/<method>/seed*/; run --stage eval first")
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    write_text_atomic(out / "tables.md", markdown_tables(summary) + "\n" + seed_markdown(valid) + "\n"
                      + actor_markdown(valid) + "\n" + world_model_markdown(valid) + "\n" + void_markdown(void)
                      + "\n" + wall_clock_table(*train_wall_clock(runs), matrix_hours(runs)))
    plot_report(valid, summary, out)
    plot_headline(summary, out)
    if (out / "runs").resolve() != runs:  # records: the valid runs under out/runs, the void ones under out/void
        if (runs / "matrix_log.jsonl").exists():  # beside the records, so a report of out/runs reads it too
            (out / "runs").mkdir(parents=True, exist_ok=True)
            shutil.copy2(runs / "matrix_log.jsonl", out / "runs" / "matrix_log.jsonl")
        for rd in valid + list(void):
            dst = out / ("void" if rd in void else "runs") / Path(*rd.parts[-3:])  # <task>/<method>/seed<N>
            dst.mkdir(parents=True, exist_ok=True)
            for name in RUN_RECORD:
                if (rd / name).exists():
                    shutil.copy2(rd / name, dst / name)
    return summary


MATRIX_METHODS = ("sparse", "sparse_d", "sparse_her", "sparse_d_her", "sparse_d_code")  # the question's pair first
ABLATIONS = ("sparse_init", "sparse_pd")


def matrix_plan(seeds=(0, 1, 2), tasks=TASKS, methods=None) -> list[tuple[str, str, int]]:
    """(task, method, seed) cells in run order: every teacher first, then the students seed by seed, so a
    stopped matrix leaves whole seeds of every method (ablations on lane); `methods` keeps only those (a
    student's teacher always stays in the plan)."""
    seeds, tasks, methods = as_names(seeds), as_names(tasks), as_names(methods)
    plan = [(task, "dense", s) for task in tasks for s in seeds]
    plan += [(task, m, s) for task in tasks for s in seeds
             for m in MATRIX_METHODS + (ABLATIONS if task == "lane" else ())]
    return [c for c in plan if methods is None or c[1] in methods or c[1] == "dense"]


def matrix_config(preset: str, task: str, method: str, seed: int, out: str = "runs",
                  overrides: list | None = None) -> Config:
    return load_config(preset, task, method, merge({"seed": seed, "out": out}, parse_sets(overrides)))


def matrix_job(preset: str, task: str, method: str, seed: int, out: str = "runs", overrides: list | None = None) -> Path:
    """One cell of the matrix: train (resuming, or skipping a finished run), then evaluate and plot its
    curves (as --stage eval does) unless eval.json is newer than the checkpoint."""
    cfg = matrix_config(preset, task, method, seed, out, overrides)
    stage = ["--stage", "teacher"] if method == "dense" else ["--stage", "student", "--method", method]
    argv = ["rpwd.py", *stage, "--task", task, "--preset", preset, "--seed", str(seed), "--out", str(out)]
    rd = train(cfg, argv=argv + (["--set", *overrides] if overrides else []))  # the cell as one CLI command
    ev = rd / "eval.json"
    if not ev.exists() or ev.stat().st_mtime < (rd / "checkpoint.pt").stat().st_mtime:
        evaluate(rd, progress=True)
        plot_run(rd)
        print(f"evaluated {rd}")
    return rd


def matrix(preset: str = "cpu", seeds=(0, 1, 2), tasks=TASKS, out: str = "runs", results: str = "results",
           overrides: list | None = None, jobs: int = 1, methods=None) -> dict:
    """Teachers, then every student (ablations on lane), eval, report. Finished runs are skipped and
    unfinished ones resume, so it can be stopped and restarted at any time. jobs > 1 runs that many cells at
    once, each in its own process with cpu_count // jobs torch threads (two 2-thread trainings on 2 cores
    slow each other several times over), its output in <run>/log.txt; a student starts once its teacher is
    done. Each cell that ran (trained, evaluated or was stopped) logs its start and end to
    <out>/matrix_log.jsonl. Stopping the matrix stops its cells."""
    check_at_least("matrix jobs", jobs)
    seeds, tasks, methods = as_names(seeds), as_names(tasks), as_names(methods)
    for task in tasks:
        check_choice("matrix task", task, TASKS)
    plan, outp = matrix_plan(seeds, tasks, methods), resolve(out)
    for method in methods or ():  # a method with no cell would drop out of the matrix unsaid
        check_choice("matrix method", method, METHODS)
        if not any(c[1] == method for c in plan):
            raise RpwdError(f"matrix method {method} has no cell on task(s) {', '.join(tasks)} "
                            f"(the ablations {', '.join(ABLATIONS)} run on lane only)")
    if not plan:
        raise RpwdError("the matrix has no cell: give at least one seed and one task")
    for cell in plan:  # every cell's config is checked before the first trains: a bad --set fails now, not hours in
        matrix_config(preset, *cell, out, overrides)
    outp.mkdir(parents=True, exist_ok=True)

    def files(cell) -> tuple:  # what a cell's work leaves: a newer checkpoint or eval.json
        rd = run_path(out, *cell)
        return tuple(f.stat().st_mtime if f.exists() else None for f in (rd / "checkpoint.pt", rd / "eval.json"))

    def record(cell, t0: float, rc: int, before: tuple) -> None:
        if rc == 0 and files(cell) == before:  # finished and evaluated by an earlier matrix: nothing ran
            return
        with open(outp / "matrix_log.jsonl", "a") as f:
            f.write(json.dumps({"task": cell[0], "method": cell[1], "seed": cell[2], "start": round(t0, 1),
                                "end": round(time.time(), 1), "rc": rc, "jobs": jobs}) + "\n")

    sets = list(overrides or []) + [f"train.threads={max(1, (os.cpu_count() or 1) // jobs)}"]
    pending, running, done, failed = list(plan), {}, set(), []
    # a stopped matrix (Ctrl-C or SIGTERM) stops its running cells too, each keeping its last checkpoint,
    # instead of leaving them training as orphans
    in_main = threading.current_thread() is threading.main_thread()  # (signal handlers live there only)
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler) if in_main else None
    try:
        if jobs <= 1:  # one cell at a time, in this process, with every thread
            for cell in plan:
                t0, before = time.time(), files(cell)
                try:
                    matrix_job(preset, *cell, out=out, overrides=overrides)
                except BaseException as e:  # stopped (Ctrl-C, SIGTERM) or failed: logged as the CLI would exit
                    record(cell, t0, exit_status(e)[0], before)
                    raise
                record(cell, t0, 0, before)
        else:  # up to `jobs` cells at once, each its own process
            while pending or running:
                for cell in [c for c in pending if c[1] == "dense" or (c[0], "dense", c[2]) in done]:
                    if len(running) >= jobs or failed:
                        break
                    log = run_path(out, *cell) / "log.txt"
                    log.parent.mkdir(parents=True, exist_ok=True)
                    # SIGTERM, not SIGINT, stops a cell: a matrix started in the background (`&`, nohup) hands its
                    # children an ignored SIGINT. Errors exit with one line and the code the CLI's do.
                    code = (f"import signal, sys, rpwd\nsignal.signal(signal.SIGTERM, signal.default_int_handler)\n"
                            f"sys.exit(rpwd.one_line_errors(rpwd.matrix_job, {preset!r}, *{cell!r}, out={out!r}, "
                            f"overrides={sets!r}))")
                    before = files(cell)
                    with open(log, "a") as f:
                        proc = subprocess.Popen([sys.executable, "-c", code], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
                    running[cell] = (proc, time.time(), log, before)
                    pending.remove(cell)
                if failed and not running:
                    break
                time.sleep(0.5)
                for cell, (proc, t0, log, before) in list(running.items()):
                    if proc.poll() is not None:
                        record(cell, t0, proc.returncode, before)
                        del running[cell]
                        if proc.returncode == 0:
                            done.add(cell)
                        else:
                            failed.append((cell, log))
    except KeyboardInterrupt:
        for proc, *_ in running.values():
            proc.terminate()
        for cell, (proc, t0, _, before) in running.items():
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            record(cell, t0, proc.returncode, before)
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if failed:
        cell, log = failed[0]
        last = (log.read_text().strip().splitlines() or ["(no output)"])[-1]
        raise RpwdError(f"matrix cell {'/'.join(map(str, cell))} failed ({last}); its output is in {log}")
    return report(out, results)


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


def explore(tasks=TASKS, episodes: int = 300, seed: int = 0, **overrides) -> dict:
    """How often a uniformly random driver (the prefill policy) meets the sparse goal: whether a sparse
    student can learn at all. Per task and split: success %, distance driven, episode length, terminations.
    With overtake, also the dense reward's audit of scripted behaviours (reward_audit). overrides: EnvConfig."""
    check_at_least("explore episodes", episodes)
    tasks = as_names(tasks)
    out = {"policy": "uniform over the 10 actions (the prefill policy is the same)", "episodes": episodes,
           "seed": seed, "env_overrides": overrides, "tasks": {}}
    for task in tasks:
        for split in SPLITS:
            env, rng = make_env(task, split, "sparse", **overrides), np.random.default_rng(seed)
            eps = [run_episode(env, lambda o, i: int(rng.integers(N_ACTIONS)), seed=seed * 1_000_003 + e) for e in range(episodes)]
            dist = np.array([sum(i["distance"] for i in ep["infos"][1:]) for ep in eps])
            steps = np.array([len(ep["infos"]) - 1 for ep in eps])
            reasons: dict[str, int] = {}
            for ep in eps:
                reasons[ep["termination"] or "truncated"] = reasons.get(ep["termination"] or "truncated", 0) + 1
            row = {"success": 100.0 * float(np.mean([ep["success"] for ep in eps])),
                   "distance_m": {"mean": round(float(dist.mean()), 1), "p90": round(float(np.percentile(dist, 90)), 1),
                                  "max": round(float(dist.max()), 1)},
                   "steps": {"mean": round(float(steps.mean()), 1), "p90": float(np.percentile(steps, 90))},
                   "terminations": dict(sorted(reasons.items())),
                   "route_length_m": round(float(np.mean([r.length for r in env.routes])), 1)}
            if task == "overtake":
                row["overtaken"] = 100.0 * float(np.mean([ep["infos"][-1]["overtaken"] for ep in eps]))
                row["exceed"] = 100.0 * float(np.mean([ep["infos"][-1]["exceed"] for ep in eps]))
            out["tasks"].setdefault(task, {})[split] = row
            print(f"explore {task}/{split}: success {row['success']:.1f}% over {episodes} episodes, "
                  f"distance mean {row['distance_m']['mean']} m", file=sys.stderr)
    if "overtake" in tasks:
        out["audit_gamma"] = TrainConfig.gamma
        out["reward_audit"] = {split: reward_audit(split, TrainConfig.gamma, **overrides) for split in SPLITS}
    return out


def reward_audit(split: str = "train", gamma: float = 0.997, **overrides) -> dict:
    """What each scripted overtake behaviour (overtake_drivers) earns under the dense reward, one episode per
    route: mean return, mean discounted return sum_t gamma^t r_t (what the agent maximises; 0.997 = 1 - 1/333),
    and success / overtaken %. overrides are EnvConfig fields, to audit a reward before training on it."""
    env = make_env("overtake", split, "dense", **overrides)
    out = {}
    for name, drive in overtake_drivers(env.cfg.lane_width).items():
        eps = [run_episode(env, drive, route=r, seed=0) for r in range(len(env.routes))]
        disc = [sum(gamma ** t * i["reward_dense"] for t, i in enumerate(ep["infos"][1:])) for ep in eps]
        out[name] = {"return": round(float(np.mean([ep["return"] for ep in eps])), 1),
                     "discounted": round(float(np.mean(disc)), 1),
                     "success": 100.0 * float(np.mean([ep["success"] for ep in eps])),
                     "overtaken": 100.0 * float(np.mean([ep["infos"][-1]["overtaken"] for ep in eps]))}
    return out


def tasks_markdown(ex: dict) -> str:
    """results/tasks.md: every route (rpwd.route_table) and the random driver's statistics (explore)."""
    out = ["### Routes (`rpwd.route_table()`)\n",
           "| task | split | route | kind | length m | turns | total turning deg | tightest radius m | lead gap m | lead speed m/s |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in route_table():
        f = lambda k: "–" if r.get(k) is None else r[k]
        out.append(f"| {r['task']} | {r['split']} | {r['route']} | {r['kind']} | {r['length_m']} | {r['turns']} | "
                   f"{r['turning_deg']} | {f('min_radius_m')} | {f('lead_gap_m')} | {f('lead_speed_ms')} |")
    out += [f"\n### A uniformly random driver (`{ex.get('command', 'rpwd.explore()')}`)\n",
            f"{ex['episodes']} episodes per task and split; {ex['policy']}.\n",
            "| task | split | success % | distance m: mean / p90 / max | steps: mean | terminations |",
            "|---|---|---|---|---|---|"]
    for task, splits in ex["tasks"].items():
        for split, row in splits.items():
            d = row["distance_m"]
            ends = ", ".join(f"{k} {v}" for k, v in row["terminations"].items())
            out.append(f"| {task} | {SPLIT_NAMES[split]} | {row['success']:.1f} | {d['mean']} / {d['p90']} / {d['max']} | "
                       f"{row['steps']['mean']} | {ends} |")
    if "reward_audit" in ex:
        out += ["\n### What scripted overtake drivers earn under the dense reward (`rpwd.reward_audit`)\n",
                f"One episode per route; discounted: sum of {ex.get('audit_gamma', TrainConfig.gamma)}^t r_t, what the agent "
                "maximises.\n",
                "| driver | " + " | ".join(f"{SPLIT_NAMES[s]}: return / discounted / success % / overtaken %" for s in SPLITS) + " |",
                "|---|" + "---|" * len(SPLITS)]
        for name in ex["reward_audit"][SPLITS[0]]:
            cells = [ex["reward_audit"][s][name] for s in SPLITS]
            out.append(f"| {name} | " + " | ".join(f"{c['return']:.0f} / {c['discounted']:.0f} / {c['success']:.0f} / "
                                                   f"{c['overtaken']:.0f}" for c in cells) + " |")
    return "\n".join(out) + "\n"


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
    acts = {"lane": lambda r: int(r.integers(N_ACTIONS)), "overtake": lambda r: int(r.integers(N_ACTIONS)),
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


def count_gflop(fn) -> float:
    """GFLOP of one call of fn (its matmuls and convolutions, forward and backward; torch's own counter), so a
    time can be read against the work done: two agents at the same sizes need not do the same work."""
    from torch.utils.flop_counter import FlopCounterMode
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() / 1e9


def bench_matmul(n: int = 2048, repeats: int = 5) -> dict:
    """GFLOP/s of one large fp32 matmul at the torch threads set now: the CPU's ceiling for the dense work
    that an update is made of, so an update's GFLOP/s says how much of the machine it uses."""
    g = torch.Generator().manual_seed(0)  # its own stream: a training run's draws stay as they were
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    t = _median_time(lambda: a @ b, repeats)
    return {"n": n, "threads": torch.get_num_threads(), "gflop_per_s": round(2 * n ** 3 / t / 1e9, 1)}


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def bench_agent_one(preset: str, repeats: int = 3, overrides: list | None = None) -> dict:
    """Update rates of one preset's sizes on a replay filled to capacity (so peak RSS is honest)."""
    import resource
    cfg = load_config(preset, "lane", "dense", overrides)
    tr = cfg.train
    torch.set_num_threads(tr.threads)
    torch.manual_seed(0)
    agent = Agent(cfg)
    env = make_env("lane", bev_size=cfg.env.bev_size)
    replay = Replay(tr.replay_capacity, env.observation_space["bev"].shape, 0)
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    n = min(tr.replay_capacity, 2000)
    for i in range(n):  # real frames, then repeated to fill (and touch) the whole ring
        a = int(rng.integers(N_ACTIONS)) if i % 3 else 7
        obs, r, term, trunc, info = env.step(a)
        replay.add_step(obs, info, a, r, terminal=term)
        if term or trunc:
            obs, info = env.reset()
    for v in (*replay.data.values(), replay.priority):
        for s in range(n, tr.replay_capacity, n):
            v[s:s + n] = v[:min(n, tr.replay_capacity - s)]
    replay.fill()
    seq, _, _ = replay.sample(tr.batch_size, tr.seq_len)
    b = agent.to_tensors(seq)

    def wm_update():
        return agent.wm_step(b)[1]

    lat = {k: v.detach() for k, v in wm_update().items()}
    n_start = lat["deter"].shape[0] * lat["deter"].shape[1]

    def imagine():
        with torch.no_grad(), agent._autocast():
            agent.imagine(lat["deter"].flatten(0, 1), lat["stoch"].flatten(0, 1))  # the acting pass; no grad here

    def ac_update():
        agent.ac_step(lat, b)

    t_wm, t_im, t_ac = (_median_time(f, repeats) for f in (wm_update, imagine, ac_update))
    t_full = _median_time(lambda: agent.update(seq), repeats)
    gflop = count_gflop(lambda: agent.update(seq))  # one more update, untimed
    steps = tr.batch_size * tr.seq_len
    return {"preset": preset, "overrides": overrides or [], "batch": f"{tr.batch_size}x{tr.seq_len}",
            "bev_size": cfg.env.bev_size, "deter": cfg.model.deter, "stoch": f"{cfg.model.stoch}x{cfg.model.classes}",
            "cnn_depth": cfg.model.cnn_depth, "units": cfg.model.units, "horizon": tr.horizon, "bf16": agent.bf16,
            "bf16_setting": tr.bf16,
            "replay_capacity": tr.replay_capacity, "wm_updates_per_s": round(1 / t_wm, 3),
            "imagine_per_s": round(1 / t_im, 3), "imagined_states_per_s": round(n_start * tr.horizon / t_im, 1),
            "ac_updates_per_s": round(1 / t_ac, 3), "full_update_s": round(t_full, 4),
            "update_gflop": round(gflop, 3), "update_gflop_per_s": round(gflop / t_full, 1),
            "replayed_steps_per_s": round(steps / t_full, 1),
            "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3)}


# the dreamerv3-torch comparison point (issue: 1.6 s per update there at these sizes, 2 threads, no compile). The
# view is named too: the cpu preset's is 32 px, and without it these rows ran at 32 px against the peer's 64
REFERENCE_SIZES = ["env.bev_size=64", "train.batch_size=16", "train.seq_len=32", "model.deter=256", "model.stoch=16",
                   "model.classes=16", "model.cnn_depth=16", "model.units=256", "model.hidden=256", "train.horizon=15"]


def bench_agent(preset: str = "cpu") -> list[dict]:
    """Each preset in its own process, so each peak RSS is its own. The paper preset only if asked."""
    runs = [("smoke", None), ("cpu", None), ("cpu", REFERENCE_SIZES), ("cpu", REFERENCE_SIZES + ["train.bf16=false"]),
            ("cpu", REFERENCE_SIZES + ["train.bf16=true"])]
    if preset == "paper":
        runs.append(("paper", None))
    out = []
    for p, over in runs:
        code = f"import json, rpwd; print(json.dumps(rpwd.bench_agent_one({p!r}, overrides={over!r})))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            raise RpwdError(f"agent bench of preset {p} failed: {r.stderr.strip().splitlines()[-1]}")
        out.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(f"bench {p} {' '.join(over or [])}: {out[-1]['full_update_s']} s/update", file=sys.stderr)
    return out


def bench_collect(preset: str = "cpu", n_envs=(1, 8, 16), rounds: int = 60) -> list[dict]:
    """Collection cost per env step: N lane envs stepped in one process with one batched policy forward
    (Agent.act) per round, at the preset's network sizes; median of 3 repeats."""
    n_envs = as_names(n_envs)
    for n in n_envs:
        check_at_least("bench collect envs", n)
    check_at_least("bench collect rounds", rounds)
    cfg = load_config(preset, "lane", "dense")
    torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(0)
    agent = Agent(cfg)
    out = []
    for n in n_envs:
        envs = [make_env("lane", bev_size=cfg.env.bev_size) for _ in range(n)]
        obs = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
        state, first = None, np.ones(n, bool)

        def collect():
            nonlocal state, first, obs
            for _ in range(rounds):
                acts, state = agent.act(stack_obs(obs), state, first)
                first = np.zeros(n, bool)
                for k, e in enumerate(envs):
                    o, _, term, trunc, _ = e.step(int(acts[k]))
                    if term or trunc:
                        o, _ = e.reset()
                        first[k] = True
                    obs[k] = o
        t = _median_time(collect, 3)
        out.append({"envs": n, "ms_per_env_step": round(1e3 * t / (rounds * n), 3),
                    "env_steps_per_s": round(rounds * n / t, 1)})
        print(f"bench collect {preset}: {n} envs, {out[-1]['ms_per_env_step']} ms per env step", file=sys.stderr)
    return out


def bench_markdown(result: dict) -> str:
    """results/bench/bench.md: the bench's tables as the README quotes them, with the machine they ran on."""
    m, pr = result["machine"], result["precision"]
    flags = ", ".join(pr["cpu_bf16_flags"]) or "none"
    code = result.get("code") or {}  # benches written before the kit recorded its commit have none
    commit = (f", rpwd at {code['commit'][:7]}{' (modified)' if code.get('modified') else ''}"
              if code.get("commit") else "")
    out = [f"# `{result['command']}`\n", f"Machine: {cpu_name(m)}, {m['cpus']} CPUs, torch {m['torch']} (capability "
           f"{m['torch_capability']}), {m['date']}{commit}. CPU bf16 flags: {flags}; `train.bf16: {pr['bf16_setting']}` "
           f"runs **{'bf16' if pr['bf16'] else 'fp32'}** here.\n",
           f"Env (sim + BEV, random actions with resets, median of {result['env']['repeats']} interleaved repeats of "
           f"{result['env']['steps_per_repeat']} steps, {result['env']['bev_size']}x{result['env']['bev_size']}):\n",
           "| env | ms / step | steps / s |", "|---|---|---|"]
    out += [f"| {k} | {v} | {result['env']['steps_per_s'][k]} |" for k, v in result["env"]["ms_per_step"].items()]
    out += ["", "Collection (lane, cpu-preset networks, one batched `Agent.act` per round over N envs, median of 3):\n",
            "| envs | ms per env step | env steps / s |", "|---|---|---|"]
    out += [f"| {c['envs']} | {c['ms_per_env_step']} | {c['env_steps_per_s']} |" for c in result["collect"]]
    out += ["", "Agent (one process per row; replay filled to capacity; median of 3):\n",
            "| sizes | batch | bf16 setting -> ran | full update s | GFLOP / update | GFLOP/s | wm upd/s | imagination/s "
            "| ac upd/s | peak RSS GB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for a in result["agent"]:
        sizes = "reference" if any("seq_len=32" in o for o in a["overrides"]) else a["preset"]
        out.append(f"| {sizes} | {a['batch']} | {a['bf16_setting']} -> {'bf16' if a['bf16'] else 'fp32'} | "
                   f"{a['full_update_s']} | {a['update_gflop']} | {a['update_gflop_per_s']} | {a['wm_updates_per_s']} | "
                   f"{a['imagine_per_s']} | {a['ac_updates_per_s']} | {a['peak_rss_gb']} |")
    mm = result["matmul"]
    out += ["", f"This CPU's fp32 ceiling: one {mm['n']}x{mm['n']} matmul runs at {mm['gflop_per_s']} GFLOP/s with "
            f"{mm['threads']} threads; an update's GFLOP/s against it is the share of the machine the update uses."]
    return "\n".join(out) + "\n"


def machine_info() -> dict:
    import platform
    import torch
    # a VM's CPU is often named only "AMD EPYC": CPUID's family and model tell its generation apart (25/17 is
    # Zen 4, 26/2 Zen 5), and two generations can round the same run differently
    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(), "cpu_model": cpuinfo("model name"),
            "cpu_family": cpuinfo("cpu family"), "cpu_model_id": cpuinfo("model"),
            "cpu_bf16_flags": sorted(cpu_flags() & set(BF16_CPU_FLAGS)), "torch": torch.__version__,
            "torch_capability": torch.backends.cpu.get_cpu_capability(), "torch_threads": torch.get_num_threads(),
            "date": time.strftime("%Y-%m-%d")}


def code_version() -> dict:
    """The git commit of the kit that ran and whether rpwd.py or configs.yaml differed from it, so a record
    names the code behind its numbers; commit None outside a git checkout."""
    def git(*args):
        r = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None
    try:
        commit = git("rev-parse", "HEAD")
        changed = git("status", "--porcelain", "--", "rpwd.py", "configs.yaml") if commit else None
    except OSError:  # no git on this machine
        commit, changed = None, None
    return {"commit": commit, "modified": bool(changed)}


def run_notebook(path: str | Path = ROOT / "tutorial.ipynb", timeout: int = 7200) -> Path:
    """Execute the tutorial top to bottom at the cpu preset and write its outputs into the file, so a
    reader sees the plots without running anything. Runs under runs/ are reused; missing ones train."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, DeadKernelError
    path = resolve(path)
    nb = nbformat.read(path, as_version=4)
    for key in ("RPWD_SMOKE", "RPWD_OUT"):  # the kernel inherits the environment: no smoke outputs
        os.environ.pop(key, None)
    kept = f"{path.name} is unchanged and runs/ keeps what trained: rerun to go on"
    try:
        NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    except CellExecutionError as e:  # its message holds the cell's whole traceback; the last line names the error
        raise RpwdError(f"a cell of {path.name} failed ({e.ename}: {e.evalue.splitlines()[-1] if e.evalue else ''}); "
                        f"{kept}") from None
    except DeadKernelError:
        raise RpwdError(f"the kernel running {path.name} died (killed, or out of memory); {kept}") from None
    nbformat.write(nb, path)
    return path


def render_strip(task: str, split: str, route: int = 0, n_frames: int = 8, seed: int = 0, scale: int = 2,
                 **overrides) -> np.ndarray:
    """A scripted episode's BEV frames, evenly spaced, side by side: (H*scale, n*(W*scale+2), 3) RGB."""
    check_at_least("render frames", n_frames)
    check_at_least("render scale", scale)
    env = make_env(task, split, "dense", **overrides)
    ep = run_episode(env, lambda o, i: scripted_action(task, i, env.cfg.lane_width), route=route, seed=seed, frames=True)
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


STAGES = ("teacher", "student", "eval", "compare", "report", "matrix", "render", "bench", "explore", "notebook")
STUDENT_METHODS = tuple(m for m in METHODS if m != "dense")


def parse_args(argv=None):
    p = _Parser(description="rpwd: reward-privileged world-model distillation on highway-env")
    p.add_argument("--stage", default="teacher", choices=STAGES)
    p.add_argument("--task", default=None, choices=TASKS, help="default lane (explore: both)")
    p.add_argument("--method", default=None, help=f"student method: {', '.join(STUDENT_METHODS)} (default sparse_d)")
    p.add_argument("--split", default=None, choices=SPLITS + ("both",), help="render: train; eval: both")
    p.add_argument("--run", default=None, help="eval, compare: the run directory")
    p.add_argument("--against", default=None, help="compare: the run or committed record (results/runs/...) to match")
    p.add_argument("--rtol", type=float, default=0.0, help="compare: numbers this close (relative) count as equal (default 0: bit for bit)")
    p.add_argument("--episodes", type=int, default=None,
                   help="eval: episodes per split (default: every route the run's train.eval_per_route times: 5, smoke 1); explore: per task and split (300)")
    p.add_argument("--video", action="store_true", help="eval: also write an MP4 of BEV frames beside reconstructions")
    p.add_argument("--runs", default="runs", help="report: root of the run directories")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="matrix: seeds")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS, help="matrix: tasks")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS),
                   help="matrix: only these methods (their teachers always run)")
    p.add_argument("--jobs", type=int, default=1, help="matrix: cells at once, each with cpu_count // jobs threads")
    p.add_argument("--results", default="results", help="matrix, report: where the report goes (default results/ next to rpwd.py)")
    p.add_argument("--route", type=int, default=0, help="render, eval --video: which of the split's routes (default 0)")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output root (default: runs/ next to rpwd.py; explore and bench: results/)")
    p.add_argument("--teacher", default=None, help="teacher checkpoint, or a teacher's run directory: its best.pt where train.keep_best kept one, else checkpoint.pt (default runs/<task>/dense/seed<seed>)")
    p.add_argument("--device", default=None, choices=["cpu", "cuda"])
    # extend: `--set a=1 --set b=2` keeps both (a plain store kept only the last flag's keys, silently)
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. train.env_steps=5000 (repeatable)")
    return p.parse_args(argv)


def config_from_args(args, method: str) -> Config:
    cli = {"seed": args.seed}
    for key in ("out", "teacher", "device"):
        if getattr(args, key) is not None:
            cli[key] = getattr(args, key)
    return load_config(args.preset, args.task, method, merge(cli, parse_sets(args.set)))


def out_of_memory(e: BaseException) -> str:
    """The one-line error for numpy's MemoryError, torch's CPU allocator ("can't allocate memory", a RuntimeError)
    or CUDA's OOM; "" for any other error. exit_status makes it the line a command ends with."""
    if not (isinstance(e, (MemoryError, torch.OutOfMemoryError))
            or (isinstance(e, RuntimeError) and "can't allocate memory" in str(e))):
        return ""
    asked = re.search(r"allocate (\d+) bytes", str(e))  # torch's CPU allocator names the bytes it asked for
    detail = f"asked for {int(asked[1]) / 2**30:.2f} GiB more" if asked else (str(e).splitlines() or ["?"])[0][:120]
    return (f"out of memory ({detail}); the run's last checkpoint, if it has one, is kept. These sizes need more "
            f"memory than this machine has: smaller train.batch_size, train.seq_len, train.replay_capacity or "
            f"model.* in another --out, or a GPU")


def exit_status(e: BaseException) -> tuple:
    """(exit code, the one line a command ends with) for an error that stops it: 130 when stopped (Ctrl-C,
    SIGTERM), 2 for bad input, a file system that said no (--out on a file, a full disk) or out of memory;
    (1, "") for any other error, a bug whose traceback is wanted."""
    if isinstance(e, KeyboardInterrupt):
        return 130, "rpwd: interrupted; the last checkpoint is kept, rerun the same command to resume"
    if isinstance(e, (RpwdError, OSError)):
        return 2, f"rpwd: error: {e}"
    oom = out_of_memory(e)
    return (2, f"rpwd: error: {oom}") if oom else (1, "")


def one_line_errors(fn, *args, **kwargs) -> int:
    """Runs fn(*args, **kwargs) as a command: its exit code is the int fn returns (0 for anything else), or
    exit_status's for an error, whose one line goes to stderr instead of a traceback (a bug's error is
    raised again). main() and each matrix cell's own process run through it, so both end alike."""
    try:
        rc = fn(*args, **kwargs)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler below, not at the interpreter's exit
    except BrokenPipeError:  # `--stage compare | head`: the reader has what it wanted and left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the final flush does not raise again
        return 141  # 128 + SIGPIPE, what a shell reports for a command whose pipe closed
    except (Exception, KeyboardInterrupt) as e:
        code, line = exit_status(e)
        if not line:
            raise
        Progress.end_line()  # (a progress bar left mid-line would swallow the start of the error)
        sys.stderr.write(line + "\n")
        return code
    return rc if isinstance(rc, int) else 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.stage != "explore" and args.task is None:
        args.task = "lane"
    return one_line_errors(run_stage, args, list(argv) if argv is not None else sys.argv[1:])


def run_stage(args, argv_list: list) -> int:
    """The stage main() was asked for, with its parsed arguments; returns the exit code."""
    if args.stage == "teacher":
        if args.method not in (None, "dense"):
            raise RpwdError(f"the teacher stage trains method 'dense'; use --stage student --method {args.method}")
        train(config_from_args(args, "dense"), argv=["rpwd.py", *argv_list])
    elif args.stage == "student":
        method = args.method or "sparse_d"
        check_choice("student method", method, STUDENT_METHODS)
        train(config_from_args(args, method), argv=["rpwd.py", *argv_list])
    elif args.stage == "eval":
        if not args.run:
            raise RpwdError("--stage eval needs --run DIR (a run directory holding checkpoint.pt)")
        video_split = "train" if args.split in (None, "both") else args.split
        if args.video:  # a route the video cannot drive fails now, not after the evaluation
            task = config_from_checkpoint(load_checkpoint(agent_file(args.run), mmap=True)).task
            check_route(args.route, len(make_routes(task, video_split)), task, video_split)
        res = evaluate(args.run, split=args.split or "both", episodes=args.episodes, seed=args.seed, progress=True)
        for sp, block in res["splits"].items():
            agg = block["aggregate"]
            print(f"{sp} ({agg['episodes']} episodes): " + ", ".join(f"{k} {agg[k]:.3g}" for k in
                                                                   OVERTAKE_METRICS + ("greedy_success",) if k in agg)
                  + f"; critic V(s0) {agg['value_t0']:.4g} against discounted return {agg['disc_return']:.4g},"
                  f" mean V {agg['value_mean']:.4g} against return-to-go {agg['return_to_go_mean']:.4g}"
                  f"; reward head {agg['reward_pred']:.4g} against {agg['reward_seen']:.4g} a step"
                  + (f"; on the {agg['terminal_steps']} terminal steps reward head {agg['terminal_reward_pred']:.4g}"
                     f" against {agg['terminal_reward_seen']:.4g}, continuation {agg['terminal_cont']:.3g} (0 seen)"
                     if "terminal_steps" in agg else "")
                  + (f"; on the {agg['crash_steps']} crashes the latent's collision flag {agg['crash_flag_pred']:.3g}"
                     " (1 seen)" if "crash_steps" in agg else ""))
        if args.video:
            print(f"wrote {write_video(args.run, video_split, args.route)}")
        print(f"wrote {resolve(args.run) / 'eval.json'} and {plot_run(args.run)}")
    elif args.stage == "compare":
        if not args.run or not args.against:
            raise RpwdError("--stage compare needs --run DIR and --against DIR (e.g. results/runs/lane/sparse/seed0)")
        res = compare_runs(args.run, args.against, args.rtol)
        what = f"{res['values']} values of {res['rows'][0]} metrics rows" + (" and eval.json" if res["eval"] else "")
        largest = (f"; largest relative difference {res['max_rel']:.2g} ({res['max_rel_at']})"
                   if res["max_rel_at"] else "")
        if res["same"]:
            print(f"same: all {what} equal (the wall clock aside)" if not res["max_rel_at"] else
                  f"same to {args.rtol:g} relative: all {what} (the wall clock aside){largest}")
        else:
            print("differ: " + "; ".join(
                ([f"config {', '.join(res['config_diff'])}"] if res["config_diff"] else [])
                + ([f"{res['rows'][0]} metrics rows against {res['rows'][1]}"] if res["rows"][0] != res["rows"][1] else [])
                + ([f"{res['differ']} of {what}, first at {res['first']}"] if res["differ"] else [])) + largest)
            if res["keys"]:
                print(f"  in {len(res['keys'])} key(s): {', '.join(res['keys'][:12])}" + (", ..." if len(res["keys"]) > 12 else ""))
        print(f"  run:     {res['machines'][0]}\n  against: {res['machines'][1]}")
        if not res["same"] and res["machines"][0] != res["machines"][1]:
            print("  (another CPU, precision, thread count or torch: another draw, not a fault)")
        return 0 if res["same"] else 1
    elif args.stage == "report":
        out = args.out or args.results
        report(args.runs, out)
        print(markdown_tables(read_json(resolve(out) / "summary.json")))
        print(void_markdown(evaluated_runs(args.runs)[1]))
        print(f"wrote {resolve(out)}/summary.json, tables.md and plots")
    elif args.stage == "matrix":
        matrix(args.preset, args.seeds, args.tasks, out=args.out or "runs", results=args.results, overrides=args.set,
               jobs=args.jobs, methods=args.methods)
    elif args.stage == "render":
        cfg = config_from_args(args, "dense")
        split = args.split if args.split in SPLITS else "train"
        strip = render_strip(args.task, split, route=args.route, seed=args.seed, **dataclasses.asdict(cfg.env))
        path = resolve(cfg.out) / "render" / f"{args.task}_{split}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        print(f"wrote {path}")
    elif args.stage == "notebook":
        if args.preset != "cpu" or args.set or args.out:  # the notebook chooses its own (RPWD_SMOKE, RPWD_OUT)
            raise RpwdError("--stage notebook remakes the tutorial's committed outputs at the cpu preset and takes "
                            "no --preset, --set or --out; RPWD_SMOKE=1 runs it with tiny networks (its first cell)")
        print(f"wrote the outputs of {run_notebook()}")
    elif args.stage == "explore":
        sets = parse_sets(args.set)
        if set(sets) - {"env"}:
            raise RpwdError(f"explore takes only env.* settings, got {', '.join(sorted(set(sets) - {'env'}))}")
        build_dataclass(EnvConfig, sets.get("env", {}), "env.")  # a bad key is named as --set spelt it
        counts = {} if args.episodes is None else {"episodes": args.episodes}  # else explore()'s own default
        res = explore((args.task,) if args.task else TASKS, seed=args.seed, **counts, **sets.get("env", {}))
        res = {"command": "python rpwd.py " + " ".join(argv_list), "machine": machine_info(), **res}
        path = resolve(args.out or "results") / "explore.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(res, indent=2))  # these overwrite committed files: a kill leaves them whole
        write_text_atomic(path.parent / "tasks.md", tasks_markdown(res))
        print(json.dumps(res["tasks"], indent=2))
        print(f"wrote {path} and {path.parent / 'tasks.md'}")
    elif args.stage == "bench":
        cfg = config_from_args(args, "dense")
        result = {"command": "python rpwd.py " + " ".join(argv_list), "machine": machine_info(),
                  "code": code_version(), "precision": precision_info(cfg.train.bf16, cfg.device),
                  "env": bench_env(size=cfg.env.bev_size), "collect": bench_collect(args.preset),
                  "agent": bench_agent(args.preset), "matmul": bench_matmul()}
        path = resolve(args.out or "results") / "bench" / "bench.json"  # a measurement, like explore's
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(result, indent=2))
        md = bench_markdown(result)
        write_text_atomic(path.parent / "bench.md", md)
        print(md)
        print(f"wrote {path} and {path.parent / 'bench.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
