"""Side by side: NM512/dreamerv3-torch's own WorldModel._train + ImagBehavior._train against rpwd's full update
(rpwd.bench_agent_one), at rpwd.REFERENCE_SIZES, fp32 (and bf16 on a CPU with bf16 units), 2 threads, one fresh
process per row, interleaved rounds, random data. Not part of the kit (nothing imports it) and none of the peer's
code is in this repository: check the peer out yourself at the commit the rows name and point NM512_DIR at it.

    git clone https://github.com/NM512/dreamerv3-torch /tmp/nm512 && git -C /tmp/nm512 checkout 6ef8646
    NM512_DIR=/tmp/nm512 python results/bench/nm512_side_by_side.py all 5 > side_by_side.json

It needs nothing beyond requirements.txt: the peer's tensorboard import is stubbed (no logging happens here). Each
row also counts its GFLOP per update (rpwd.count_gflop, torch's FlopCounterMode, over one more untimed update): the
two agents at the same sizes do different amounts of work, and a time per update read against it, and against one
2048x2048 fp32 matmul's GFLOP/s (the CPU's ceiling), says whether a row is slow because it does more or because it
runs worse."""
import json, os, subprocess, sys, time, statistics
from pathlib import Path
ROW = sys.argv[1] if len(sys.argv) > 1 else "all"
NM = os.environ.get("NM512_DIR", "/tmp/nm512")
KIT = str(Path(__file__).resolve().parents[2])  # the repository root, where rpwd.py lies

def nm512_once(repeats=3):
    import types, numpy as np, torch
    sys.modules["torch.utils.tensorboard"] = types.SimpleNamespace(SummaryWriter=object)
    sys.path.insert(0, NM)
    import yaml, models, tools
    torch.set_num_threads(2); torch.manual_seed(0)
    def num(v):  # YAML 1.1 reads 1e-4 as a string; NM512 converts its config the same way
        if isinstance(v, dict): return {k: num(x) for k, x in v.items()}
        if isinstance(v, str):
            try: return float(v)
            except ValueError: return v
        return v
    sys.path.insert(0, KIT)
    import rpwd  # the sizes come from rpwd.REFERENCE_SIZES, so both rows run the same ones
    ref = rpwd.load_config("cpu", "lane", "dense", rpwd.REFERENCE_SIZES)
    m, tr, px = ref.model, ref.train, ref.env.bev_size
    cfg = num(yaml.safe_load(open(f"{NM}/configs.yaml"))["defaults"])
    cfg.update(size=[px, px], dyn_deter=m.deter, dyn_hidden=m.hidden, dyn_stoch=m.stoch, dyn_discrete=m.classes,
               units=m.units, batch_size=tr.batch_size, batch_length=tr.seq_len, imag_horizon=tr.horizon, device="cpu",
               compile=False, precision=32, num_actions=10)
    cfg["encoder"] = {**cfg["encoder"], "cnn_depth": m.cnn_depth}
    cfg["decoder"] = {**cfg["decoder"], "cnn_depth": m.cnn_depth}
    cfg["actor"] = {**cfg["actor"], "dist": "onehot", "std": "none"}
    c = types.SimpleNamespace(**cfg)
    import gymnasium as gym
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (px, px, 3), np.uint8),
                                 "is_first": gym.spaces.Box(0, 1, (1,), np.uint8), "is_terminal": gym.spaces.Box(0, 1, (1,), np.uint8)})
    act_space = gym.spaces.Discrete(10)
    wm = models.WorldModel(obs_space, act_space, 0, c)
    beh = models.ImagBehavior(c, wm)
    rng = np.random.default_rng(0)
    B, T = tr.batch_size, tr.seq_len
    data = {"image": rng.integers(0, 255, (B, T, px, px, 3)).astype(np.uint8),
            "action": np.eye(10, dtype=np.float32)[rng.integers(0, 10, (B, T))],
            "reward": rng.normal(size=(B, T)).astype(np.float32),
            "is_first": np.zeros((B, T), np.float32), "is_terminal": np.zeros((B, T), np.float32),
            "discount": np.ones((B, T), np.float32)}
    data["is_first"][:, 0] = 1
    reward = lambda f, s, a: wm.heads["reward"](wm.dynamics.get_feat(s)).mode()
    def step():
        post, context, mets = wm._train(data)
        beh._train(post, reward)
    step()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter(); step(); ts.append(time.perf_counter() - t)
    return [statistics.median(ts), rpwd.count_gflop(step)]  # the work of one more update, untimed, as rpwd's row

def rpwd_once(repeats=3, bf16="false"):
    sys.path.insert(0, KIT)
    import rpwd
    r = rpwd.bench_agent_one("cpu", repeats, rpwd.REFERENCE_SIZES + [f"train.bf16={bf16}"])
    return [r["full_update_s"], r["update_gflop"]]

if ROW == "nm512":
    print(json.dumps(nm512_once())); sys.exit()
if ROW == "rpwd":
    print(json.dumps(rpwd_once())); sys.exit()
if ROW == "rpwd_bf16":
    print(json.dumps(rpwd_once(bf16="true"))); sys.exit()
if not Path(NM, "models.py").exists():
    sys.exit(f"error: NM512_DIR={NM} holds no dreamerv3-torch checkout (see this file's docstring)")
rows = {"NM512/dreamerv3-torch@6ef8646 fp32, reference sizes": "nm512", "rpwd fp32, reference sizes": "rpwd"}
sys.path.insert(0, KIT); import rpwd
if rpwd.use_bf16("auto"):  # a CPU with bf16 units, where the kit's default runs bf16: time that too
    rows["rpwd bf16 (train.bf16: auto here), reference sizes"] = "rpwd_bf16"
rounds, gflop = {k: [] for k in rows}, {}
for r in range(int(sys.argv[2]) if len(sys.argv) > 2 else 3):
    for name, row in rows.items():
        out = subprocess.run([sys.executable, __file__, row], capture_output=True, text=True)
        if out.returncode: print(out.stderr[-2000:]); sys.exit(1)
        t, gflop[name] = json.loads(out.stdout.strip().splitlines()[-1])
        rounds[name].append(round(t, 4))
        print(name, rounds[name][-1], file=sys.stderr, flush=True)  # stdout holds only the JSON
import torch
torch.set_num_threads(2)  # as in every row, for the matmul ceiling below
med = {k: statistics.median(v) for k, v in rounds.items()}
base = med["NM512/dreamerv3-torch@6ef8646 fp32, reference sizes"]
print(json.dumps({"command": "python results/bench/nm512_side_by_side.py " + " ".join(sys.argv[1:]), "what": "Interleaved rounds, one process per row: NM512/dreamerv3-torch (its own _train methods, fp32) against rpwd's full update at the reference sizes (fp32, and bf16 where the CPU has bf16 units)",
                  "date": time.strftime("%Y-%m-%d %H:%M"), "machine": rpwd.machine_info(), "reference_sizes": rpwd.REFERENCE_SIZES,
                  "rounds_s": rounds, "median_s": med, "speedup_vs_nm512_fp32": {k: round(base / v, 2) for k, v in med.items()},
                  "gflop_per_update": {k: round(v, 2) for k, v in gflop.items()},
                  "gflop_per_s": {k: round(gflop[k] / v, 1) for k, v in med.items()},
                  "matmul_2048_fp32": rpwd.bench_matmul()}, indent=1))
