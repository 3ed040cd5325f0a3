"""Per-tick latency of the live critic: the rows of the paper's serving table, and load.

One tick is the full serving step: six views (the ALOHA layout: three cameras and a gripper ROI
of each) cropped, resized and encoded by DINOv3, then the ValueFormer head over a full 16-sample
window. Rows, each timed over --ticks ticks after --warmup:

  per-view batch-1, float32, host copies   the original stack: one forward pass per view, each
                                           CLS copied to the host, concatenated there
  batched x6 on device, float32            one forward pass of all views, features stay put
  batched x6 on device, TF32               (CUDA only)
  batched x6 on device, bf16 autocast
  server, K sessions at 2 Hz               the real websocket server on loopback, encoding in
                                           float32 (TF32 on CUDA) and then in bf16; K client
                                           threads each ticking at --rate-hz; client round trip
                                           and the server's own tick

Also the largest change of the features and of V_mc / p_fail against the per-view float32 path.
The model is the paper's architecture with random weights (timings do not depend on them); the
encoder is random-initialised. On a CPU use a small DINOv3 (the default: ViT-S/16 at 112 px); the
ratios are what carry to a GPU. Run:

    python experiments/bench_serve.py [--size vit-s16] [--resolution 112] [--sessions 1,2,4]
"""

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from features.dinov3 import load_model
from features.encoders import ViewEncoder, pick_device
from features.model_torch import ValueFormerTorch
from features.serve import Critic, CriticServer, ServeOptions
from features.views import ALOHA_VIEWS
from vfjax.client import CriticClient
from vfjax.config import get_config, override
from vfjax.formats.export import (
    CONFIG_FILE,
    FORMAT,
    FORMAT_VERSION,
    WEIGHTS_FILE,
    write_safetensors,
)


def parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="vit-s16")
    p.add_argument("--resolution", type=int, default=112)
    p.add_argument("--image", default="240x320", help="camera image HxW")
    p.add_argument("--ticks", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--sessions", default="1,2,4", help="K concurrent sessions of the load rows")
    p.add_argument("--rate-hz", type=float, default=2.0)
    p.add_argument("--device", default=None)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (1: on a shared CPU, OpenMP's spinning threads stall each other)",
    )
    return p


class Bench:
    """The encoder, the head and the camera images of one benchmark (`parser()`'s arguments;
    `model_overrides`: config overrides of the head besides model.view_dim)."""

    def __init__(self, args, model_overrides=()):
        self.args = args
        self.dev = dev = pick_device(args.device)
        torch.set_num_threads(args.threads)
        H, W = (int(x) for x in args.image.split("x"))
        self.H, self.W = H, W
        rng = np.random.default_rng(0)
        self.cams = cams = ALOHA_VIEWS.cameras
        self.frames_np = [
            {c: rng.integers(0, 256, (H, W, 3), np.uint8) for c in cams} for _ in range(4)
        ]
        self.model, self.info = load_model(None, size=args.size, random_init=True, seed=0)
        self.d = d = self.model.config.hidden_size
        # model.matmul explicit (the export's config records it); view_dim: the encoder's width
        overrides = ["model.matmul=float32", *model_overrides, f"model.view_dim={d}"]
        self.cfg = cfg = override(get_config("paper-main"), overrides).model
        self.head = ValueFormerTorch(vars(cfg)).to(dev).eval()
        S = cfg.seq_len
        self.state = torch.zeros(1, S, cfg.state_dim, device=dev)
        self.times = torch.zeros(1, S, 2, device=dev)
        self.history = torch.zeros(1, S - 1, cfg.n_views * d, device=dev)

    def encoder(self, bf16=False, tf32=False):
        a = self.args
        return ViewEncoder(
            self.model, dict(self.info), ALOHA_VIEWS, a.resolution, self.dev, bf16=bf16, tf32=tf32
        )

    def sync(self):
        if self.dev.type == "cuda":
            torch.cuda.synchronize()

    @torch.inference_mode()
    def run_head(self, feats):
        window = torch.cat([self.history, feats[None, None]], 1)
        v_mc, v_bin = self.head(window, self.state, self.times)
        return torch.sigmoid(v_mc).item(), 1 - torch.sigmoid(v_bin).item()

    @torch.inference_mode()
    def per_view_tick(self, enc, frames):
        host = []
        for j, v in enumerate(enc.views.views):
            x = torch.from_numpy(frames[v.camera])[None].to(self.dev)
            host.append(enc.embed(enc.preprocess(j, x)).cpu().numpy())  # one host copy per view
        feats = torch.from_numpy(np.concatenate(host, axis=1)[0]).to(self.dev)
        return feats, self.run_head(feats)

    @torch.inference_mode()
    def batched_tick(self, enc, frames):
        batch = {
            c: torch.from_numpy(f)[None].to(self.dev, non_blocking=True) for c, f in frames.items()
        }
        feats = enc.encode(batch)[0]
        return feats, self.run_head(feats)

    def set_tf32(self, on):
        if self.dev.type == "cuda":  # a process-wide switch: set before each tick of a variant
            torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = on

    def tick_rows(self, keep_going=lambda: True):
        """The rows of the serving table: [(name, ms per tick or None where CUDA only, max|dF|,
        max|dV|)], the first the baseline. `keep_going()` is asked before each round of ticks
        (one of each variant) after the first timed one; False ends the ticks there
        (`self.timed_ticks`: how many rounds were timed)."""
        a = self.args
        # The variants run interleaved, one tick of each in turn, so that whatever else the
        # machine is doing at a moment slows all of them alike (these CPUs are shared).
        variants = [
            ("per-view batch-1, float32, host copies", self.per_view_tick, self.encoder(), False),
            ("batched x6 on device, float32", self.batched_tick, self.encoder(), False),
            ("batched x6 on device, TF32", self.batched_tick, self.encoder(tf32=True), True),
            ("batched x6 on device, bf16 autocast", self.batched_tick, self.encoder(bf16=True), False),
        ]  # fmt: skip
        if self.dev.type != "cuda":
            variants[2] = (variants[2][0], None, None, None)
        times_ms = {v[0]: [] for v in variants}
        outs = {}
        self.timed_ticks = 0
        for k in range(a.warmup + a.ticks):
            if k > a.warmup and not keep_going():
                break
            for name, fn, enc, tf32 in variants:
                if fn is None:
                    continue
                self.set_tf32(tf32)
                self.sync()
                t0 = time.perf_counter()
                outs[name] = fn(enc, self.frames_np[k % len(self.frames_np)])
                self.sync()
                if k >= a.warmup:
                    times_ms[name].append(1e3 * (time.perf_counter() - t0))
            self.timed_ticks += k >= a.warmup
        self.set_tf32(False)
        ref_f, ref_v = outs[variants[0][0]]
        rows = []
        for name, fn, _, _ in variants:
            if fn is None:
                rows.append((name, None, None, None))
                continue
            f, val = outs[name]
            df = float((f.float().cpu() - ref_f.float().cpu()).abs().max())
            dv = max(abs(x - y) for x, y in zip(val, ref_v, strict=True))
            rows.append((name, np.array(times_ms[name]), df, dv))
        return rows

    def write_export(self) -> Path:
        """An export of the head (random weights) and the encoder's metadata, for the server."""
        a, cfg, d = self.args, self.cfg, self.d
        tmp = Path(tempfile.mkdtemp())
        meta_enc = {
            **self.info, "resolution": a.resolution, "patch_size": 16, "compute_dtype": "float32"
        }  # fmt: skip
        (tmp / CONFIG_FILE).write_text(json.dumps({
            "format": FORMAT, "format_version": FORMAT_VERSION, "model": vars(cfg),
            "time_features": cfg.time_features, "nominal_horizon_s": cfg.nominal_horizon_s,
            "stride_s": 1 / a.rate_hz, "state_dim": cfg.state_dim, "state_key": "observation.state",
            "views": ALOHA_VIEWS.to_json(), "cameras": list(self.cams), "view_dim": d,
            "encoder": meta_enc, "encoder_provenance": "random-initialised (benchmark)",
            "ensemble": False, "members": [0],
            "alert": {"threshold": 0.5, "threshold_source": "default"},
        }))  # fmt: skip
        weights = {k: v.cpu().numpy() for k, v in self.head.state_dict().items()}
        write_safetensors(tmp / WEIGHTS_FILE, weights)
        return tmp

    def load(self, port, n_sessions):
        """K clients ticking at rate_hz each, staggered: (round trips, server ticks, late ticks)."""
        a, cfg = self.args, self.cfg
        period = 1 / a.rate_hz
        round_trip, server_ms, late = [], [], [0]

        def session(i):
            with CriticClient(f"ws://127.0.0.1:{port}") as c:
                start = time.perf_counter() + i * period / n_sessions
                for k in range(a.warmup + a.ticks):
                    delay = start + k * period - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    else:
                        late[0] += 1
                    t0 = time.perf_counter()
                    f = self.frames_np[k % len(self.frames_np)]
                    r = c.infer(f, np.zeros(cfg.state_dim, np.float32), k * period)
                    if k >= a.warmup:
                        round_trip.append(1e3 * (time.perf_counter() - t0))
                        server_ms.append(r["timing_ms"]["total"])

        threads = [threading.Thread(target=session, args=(i,)) for i in range(n_sessions)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return np.array(round_trip), np.array(server_ms), late[0]

    def load_rows(self, sessions=None, keep_going=lambda: True):
        """The real server on loopback, float32 (TF32 on CUDA) and then bf16, under each K of
        `sessions` (default --sessions): {(compute, K): (round trips ms, server ticks ms, late)}.
        `keep_going()` is asked before each K; False ends the rows there."""
        if sessions is None:
            sessions = [int(x) for x in self.args.sessions.split(",")]
        tmp = self.write_export()
        loads = {}
        computes = (("float32" if self.dev.type == "cpu" else "TF32", False), ("bf16", True))
        for compute, bf16 in computes:
            critic = Critic(tmp, self.encoder(bf16=bf16, tf32=True), ServeOptions())
            server = CriticServer(critic, "127.0.0.1", 0)
            self.set_tf32(True)  # the server's default on CUDA
            port = server.start_in_thread()
            try:
                for k in sessions:
                    if not keep_going():
                        break
                    loads[compute, k] = self.load(port, k)
            finally:
                server.stop()
        return loads


def stats(ms):
    return f"{ms.mean():8.1f} {np.percentile(ms, 50):8.1f} {np.percentile(ms, 90):8.1f}"


def main():
    args = parser().parse_args()
    b = Bench(args)
    rows = b.tick_rows()
    loads = b.load_rows()
    cfg, S = b.cfg, b.cfg.seq_len
    ref_ms = rows[0][1]
    print(
        f"DINOv3 {args.size} (random init) at {args.resolution} px, 6 views of {b.H}x{b.W} images, "
        f"head {cfg.n_layers} layers d={cfg.d_model} window {S}; device {b.dev}, "
        f"torch threads {torch.get_num_threads()}; {args.ticks} ticks after {args.warmup} warm-up"
    )
    print(f"{'row':56s} {'mean ms':>8s} {'p50':>8s} {'p90':>8s} {'x (p50)':>8s}  max|dF|  max|dV|")
    for name, ms, df, dv in rows:
        if ms is None:
            print(f"{name:56s} {'n/a (CUDA only)':>26s}")
            continue
        x = np.median(ref_ms) / np.median(ms)
        print(f"{name:56s} {stats(ms)} {x:7.2f}x  {df:.1e}  {dv:.1e}")
    for (compute, n), (rt, sv, late) in loads.items():
        label = f"server {compute}, {n} session(s) at {args.rate_hz:g} Hz each: round trip"
        print(f"{label:56s} {stats(rt)} {np.median(ref_ms) / np.median(rt):7.2f}x")
        duty = n * args.rate_hz * sv.mean() / 1e3
        print(
            f"{'  of which the server tick':56s} {stats(sv)}   duty {100 * duty:.0f}%, late {late}"
        )


if __name__ == "__main__":
    main()
