# Named config blocks, merged in order: defaults -> presets[<preset>] -> tasks[<task>] -> methods[<method>],
# then --set key=value. Every key must exist in rpwd.Config (unknown keys fail with a message).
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
  # the whole pipeline in seconds: tiny nets, a few hundred env steps
  smoke:
    env: {max_steps: 150}
    model: {cnn_depth: 4, vec_units: 8, deter: 32, stoch: 4, classes: 4, hidden: 32, units: 32, layers: 1}
    train: {env_steps: 300, prefill: 150, batch_size: 4, seq_len: 8, train_ratio: 32, replay_capacity: 2000,
            horizon: 5, eval_every: 300, eval_episodes: 1, log_every: 100, ckpt_every: 10}
  # sized for a 2-core CPU, where one update costs as much as hundreds of env steps: many cheap env steps
  # (8 envs, one batched policy forward), short sequences and ratio 12 (1 312 updates; at ratio 8 only one
  # lane teacher seed in three learnt, and a depth-8, 128-unit net at ratio 12 learnt and then lost it)
  cpu:
    env: {success_reward: 200.0, collision_penalty: 150.0}  # the authors' released sparse reward (paper: 1 / 0)
    model: {cnn_depth: 16, deter: 256, stoch: 16, classes: 16, hidden: 256, units: 256, layers: 2}
    # (lrs above the paper's 1e-4 / 3e-5: with those the actor was still near-uniform after 650 updates)
    train: {env_steps: 30000, prefill: 2000, envs: 8, batch_size: 16, seq_len: 16, train_ratio: 12, replay_capacity: 30000,
            wm_lr: 3.0e-4, ac_lr: 1.0e-4, eval_every: 5000, eval_episodes: 12, log_every: 1000}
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
