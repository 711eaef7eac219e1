# Named config blocks, merged in order: defaults -> presets[<preset>] -> tasks[<task>] -> methods[<method>],
# then --set key=value. Every key must exist in rpwd.Config (unknown keys fail with a message).
defaults:
  seed: 0
  device: cpu
  env:
    bev_size: 64
    max_steps: 1000

presets:
  smoke: {}
  cpu: {}
  paper:
    env:
      bev_size: 128

tasks:
  lane: {}
  overtake: {}

methods:
  dense: {}
