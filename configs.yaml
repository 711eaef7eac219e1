# Named config blocks, merged in order: defaults -> presets[<preset>] -> tasks[<task>] ->
# presets[<preset>].tasks[<task>] (a setting of one preset for one task) -> methods[<method>], then --set key=value.
# Every key must exist in rpwd.Config (unknown keys fail with a message).
# The method table itself (what each method flag means) is rpwd.METHODS; a methods block here only
# tunes that method's knobs.
defaults:
  seed: 0
  device: cpu
  out: runs
  env:
    bev_size: 64
    max_steps: 1000

presets:
  # the whole pipeline in seconds: tiny nets, a few hundred env steps, an update every 4 env steps (ratio 8 at 4 x 8;
  # at 32, one a step, updates took a third of the test suite's time: the suite 582-731 s against 800-1004 before,
  # interleaved on the Zen 3 EPYC without bf16 units, fp32, results/measured.md, session 64)
  smoke:
    env: {max_steps: 150}
    model: {cnn_depth: 4, vec_units: 8, deter: 32, stoch: 4, classes: 4, hidden: 32, units: 32, layers: 1}
    train: {env_steps: 300, prefill: 150, batch_size: 4, seq_len: 8, train_ratio: 8, replay_capacity: 2000,
            horizon: 5, eval_every: 300, eval_episodes: 1, eval_per_route: 1, log_every: 100, ckpt_every: 10,
            guest_reading: false}
  # sized for a 2-core CPU, where one update costs as much as hundreds of env steps: a 32 px view, small nets
  # and ratio 24 (1 687 updates). Small nets trained often learnt where big ones trained rarely did: the lane
  # teacher, seed 0, reached 83% sampled success at 10 000 env steps and 100% at 20 000 with these sizes, while
  # 16-channel CNN, 256-unit nets at ratio 12 still had 0% at 15 000 (both two at a time on the 2-core Xeon without bf16 units, fp32).
  cpu:
    env: {bev_size: 32, success_reward: 200.0, collision_penalty: 150.0}  # authors' released sparse reward (paper: 1 / 0)
    model: {cnn_depth: 8, deter: 128, stoch: 16, classes: 16, hidden: 128, units: 128, layers: 2}
    # (lrs above the paper's 1e-4 / 3e-5: with those the actor was still near-uniform after 650 updates; the
    # replay holds the whole run, reset frames included)
    train: {env_steps: 20000, prefill: 2000, envs: 8, batch_size: 16, seq_len: 16, train_ratio: 24, replay_capacity: 30000,
            wm_lr: 3.0e-4, ac_lr: 3.0e-4, eval_every: 5000, eval_episodes: 12, log_every: 1000}
    tasks:
      lane:
        methods:
          # the teacher only: at 20 000 env steps two lane teachers of nine (Xeon seed 2: 53%, AMD EPYC seed 1 of the
          # rerun: 58%) missed the same seen routes at 15 000 and 20 000 env steps; at 30 000 all four tried (that
          # one resumed, the rerun's three) drove every seen route (results/measured.md). Students keep 20 000
          dense:
            train: {env_steps: 30000}
      # the overtake teachers that passed the lead began at 10 000-30 000 env steps, and the one that passed most
      # (seed 1) passed in 92-100% from 25 000 on (results/variants/README.md)
      overtake:
        train: {env_steps: 30000}
        methods:
          # the teacher only. Its world model did not foresee a crash (reward head +9 where -485 came), and the
          # three teachers without these rammed the lead; with them, seeds 0 and 1 pass it without a crash and
          # seed 2 still rams (results/measured.md). A quarter of each batch holds a terminal step, the reward and
          # continuation losses x10, and a time-to-collision term in the dense reward (the approach, not only
          # the crash). The same levers made a lane teacher and two overtake students worse, so only here.
          # None of those teachers came back into its lane after the pass; with three of the eight envs driven by
          # the scripted overtake (demonstrations of the way back, the privileged teacher's only) and the +200
          # overtake bonus paid over the way back (ot_overtake_spread) seed 0 completes the overtake in 96.7% of
          # the seen episodes and seed 2 passes without a crash (results/measured.md, session 23). At 30 000 env
          # steps zero to two of three seeds completed the overtake (four draws: 1, 0, 1, 1); trained on to 50 000,
          # keeping the weights of its best training evaluation (a policy that overtakes at one evaluation can ram
          # the lead at the next), two of three in both draws (results/measured.md, sessions 30 and 36)
          dense:
            env: {ot_ttc: 20.0, ot_overtake_spread: true}
            train: {env_steps: 50000, keep_best: true, terminal_frac: 0.25, reward_loss_scale: 10.0, cont_scale: 10.0,
                    scripted_envs: 3}
  # the paper's Tables wm-arch and ac-train, for a GPU
  paper:
    env: {bev_size: 128}
    model: {cnn_depth: 96, vec_units: 16, deter: 4096, stoch: 32, classes: 32, hidden: 1024, units: 1024, layers: 5}
    train: {env_steps: 200000, prefill: 5000, batch_size: 16, seq_len: 64, train_ratio: 512, replay_capacity: 100000,
            prioritized: true, alpha: 0.7, beta: 0.7, horizon: 15, wm_lr: 1.0e-4, ac_lr: 3.0e-5, eval_every: 10000}

tasks:
  lane: {}
  overtake: {}

methods:
  dense:
    train: {reward_scale: 100.0}   # paper: teacher trains on the dense reward x100
  sparse: {}
  sparse_her: {}
  sparse_d: {}
  sparse_d_her: {}
  sparse_d_code: {}
  sparse_init: {}
  sparse_pd: {}
