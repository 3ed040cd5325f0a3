"""Training throughput at the paper's main shapes: the jitted JAX epoch vs the PyTorch stack.

In one process, on the same random corpus (20,000 rows of 6 x 1024 features, windows of 16,
batch 256): the vfjax epoch program (sampling, gathering, model, loss and AdamW under one
`lax.scan`) in float32 and with bf16 matmuls, each with the byte dropout draws (the default)
and with flax's float32 ones, and with `train.windows_per_draw` K > 1 (windows sharing frames;
`--windows-per-draw`); the PyTorch twin (`features.model_torch`, the paper's own stack) with
the same loss and AdamW, eager float32, eager bf16 autocast, both again with the last layer run
for the last token alone as vfjax runs it, and, with --compile, `torch.compile`.
Also: model FLOPs per window (XLA's cost analysis of one training step), the achieved FLOP/s
against a jitted 4096^2 matmul measured here, and the share of the step spent sampling and
gathering. Run: `python experiments/bench_train.py [--steps 8] [--compile]`.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch

from features.model_torch import ValueFormerTorch
from vfjax.config import get_config, override
from vfjax.data import Corpus, EpisodeRecord, build_train_data
from vfjax.train import HParams, make_train

ROWS, EP_LEN = 20_000, 160
FEATURES_DTYPE = ["float16"]  # set by --features-dtype


def random_features(rng, rows: int, width: int, dtype, chunk: int = 8192) -> np.ndarray:
    """Standard normal features, drawn in chunks of rows (no float64 copy of the whole)."""
    out = np.empty((rows, width), dtype)
    for i in range(0, rows, chunk):
        out[i : i + chunk] = rng.standard_normal((min(chunk, rows - i), width), np.float32)
    return out


def corpus(cfg, rows: int | None = None):
    """A random corpus of `rows` rows (default ROWS) in episodes of EP_LEN samples, one failure
    in ten."""
    rows = ROWS if rows is None else rows
    rng = np.random.default_rng(0)
    n_ep = rows // EP_LEN
    rows = n_ep * EP_LEN
    F = cfg.model.n_views * cfg.model.view_dim
    records = tuple(
        EpisodeRecord(e, "rollout", e * EP_LEN, EP_LEN, EP_LEN * 0.5) for e in range(n_ep)
    )
    t = np.tile(np.arange(EP_LEN) * 0.5, n_ep).astype(np.float32)
    c = Corpus(
        # float16, as `vf extract` stores features by default (--features-dtype float32 for
        # the store's other choice); the PyTorch stack keeps them in float32.
        features=random_features(rng, rows, F, FEATURES_DTYPE[0]),
        state=rng.normal(size=(rows, cfg.model.state_dim)).astype(np.float32),
        timestamp=t,
        takeover=np.zeros(rows, bool),
        episodes=records,
    )
    from vfjax.formats.annotations import EpisodeAnnotation

    anns = {
        e: EpisodeAnnotation(e, "failure", stages_done=2, t_fail=40.0) if e % 10 == 0
        else EpisodeAnnotation(e, "success")
        for e in range(n_ep)
    }  # fmt: skip
    return c, anns


def jax_epochs(cfg, steps, rows=None):
    """(a function that runs one epoch of `steps` steps and returns its seconds without the
    validation pass the epoch ends with, the first call's seconds, data, trainer, hp)."""
    c, anns = corpus(cfg, rows)
    # Train on just enough rows for `steps` steps; validate on one chunk (timed apart).
    val = list(range(0, len(c.episodes), len(c.episodes) // 2))[:1]
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=val)
    n_train = steps * cfg.train.batch_size
    trainer = make_train(cfg, data, n_train)
    hp = jax.tree.map(lambda x: x[None], HParams.from_config(cfg))
    init = jax.jit(jax.vmap(trainer.init))
    epoch = jax.jit(jax.vmap(trainer.epoch, in_axes=(0, 0, None)), donate_argnums=0)
    evaluate = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, 0, None)))
    state = init(hp)
    t0 = time.perf_counter()
    state, m = epoch(state, hp, data)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(evaluate(state.params, hp, data))

    def run() -> float:
        nonlocal state
        t0 = time.perf_counter()
        state, m = epoch(state, hp, data)
        jax.block_until_ready(m)
        t1 = time.perf_counter()
        jax.block_until_ready(evaluate(state.params, hp, data))
        validation_s = time.perf_counter() - t1
        return t1 - t0 - validation_s  # the epoch includes one validation pass

    return run, compile_s, data, trainer, hp


def bench_jax(cfg, steps, repeats=3, rows=None):
    run, compile_s, data, trainer, hp = jax_epochs(cfg, steps, rows)
    step_s = float(np.median([run() for _ in range(repeats)])) / steps
    return step_s, compile_s, data, trainer, hp


def interleaved(cfg, steps, rounds, torch_mode="bf16-last"):
    """The JAX step (cfg) and the PyTorch twin's (`torch_mode`), `steps` steps of each timed one
    after the other in each round (JAX first in even rounds, PyTorch first in odd ones), so that
    the machine's drift hits both alike: (JAX windows/s per round, PyTorch windows/s per round)."""
    run, *_ = jax_epochs(cfg, steps)
    torch_steps, _ = torch_stepper(cfg, torch_mode)
    B = cfg.train.batch_size
    jax_rate, torch_rate = [], []
    timed = [(jax_rate, run), (torch_rate, lambda: torch_steps(steps))]
    for r in range(rounds):
        for rates, seconds in timed[:: -1 if r % 2 else 1]:
            rates.append(B * steps / seconds())
    return jax_rate, torch_rate


def sampling_share(cfg, data, trainer, hp, steps):
    """Time of the epoch's sampling + batch gathering alone (`Trainer.sample_batch`), per step."""
    from vfjax.data import row_labels
    from vfjax.train import sampling_probabilities

    hp1 = jax.tree.map(lambda x: x[0], hp)

    @jax.jit
    def gather_only(key):
        labels = row_labels(data, hp1.labels)
        cdf = jnp.cumsum(sampling_probabilities(data, hp1))

        def step(acc, k):
            (f, index, state, time_f), rows = trainer.sample_batch(data, cdf, k)
            x = f.sum() + state.sum() + time_f.sum() + (0 if index is None else index.sum())
            return acc + x + labels.v_mc[rows].sum(), None

        return jax.lax.scan(step, 0.0, jax.random.split(key, steps))[0]

    jax.block_until_ready(gather_only(jax.random.key(0)))
    t0 = time.perf_counter()
    jax.block_until_ready(gather_only(jax.random.key(1)))
    return (time.perf_counter() - t0) / steps


def step_flops(cfg):
    """XLA's FLOP count of one training step's model: forward and backward of the loss on a batch
    (with `train.windows_per_draw` K > 1, on the batch's shared frames)."""
    from vfjax.losses import bin_loss, mc_loss
    from vfjax.model import ValueFormer, init_params
    from vfjax.ops import matmul_of

    m, B, K = cfg.model, cfg.train.batch_size, cfg.train.windows_per_draw
    model = ValueFormer(m)
    params = jax.eval_shape(lambda k: init_params(m, k), jax.random.key(0))
    F = m.n_views * m.view_dim
    # as `features_for` gives (model.matmul=auto resolved as training resolves it)
    fdt = jnp.bfloat16 if matmul_of(m.matmul) == "bfloat16" else jnp.float32
    if K == 1:
        frames, index = jax.ShapeDtypeStruct((B, m.seq_len, F), fdt), None
    else:
        frames = jax.ShapeDtypeStruct((B // K * (m.seq_len + K - 1), F), fdt)
        index = jax.ShapeDtypeStruct((B, m.seq_len), jnp.int32)
    x = (
        jax.ShapeDtypeStruct((B, m.seq_len, m.state_dim), jnp.float32),
        jax.ShapeDtypeStruct((B, m.seq_len, 2), jnp.float32),
    )
    target = jax.ShapeDtypeStruct((B,), jnp.float32)

    def loss(params, f, index, s, t, v, key):
        v_mc, v_bin = model.apply(
            {"params": params}, f, s, t, train=True, frame_index=index, rngs={"dropout": key}
        )
        return mc_loss(v_mc, v, v, 1.0) + bin_loss(v_bin, v, v)

    key = jax.eval_shape(jax.random.key, 0)
    lowered = jax.jit(jax.value_and_grad(loss)).lower(params, frames, index, *x, target, key)
    cost = lowered.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


def matmul_peak(dtype_in, out=jnp.float32, n=4096):
    a = jnp.ones((n, n), dtype_in)
    f = jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=out))
    jax.block_until_ready(f(a, a))
    t0 = time.perf_counter()
    for _ in range(5):
        jax.block_until_ready(f(a, a))
    return 2 * n**3 * 5 / (time.perf_counter() - t0)


def _median_ms(f, *args, repeats=7):
    f(*args).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(*args).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def dropout_draws():
    """ms for one 256 x 16 x 1024 dropout mask (the FFN's): flax's float32 Bernoulli, bytes
    from 32-bit words (`byte_dropout`, the default), and JAX's own 8-bit bits."""
    from vfjax.ops import byte_dropout

    x = jnp.ones((256, 16, 1024), jnp.float32)
    key = jax.random.key(0)
    bern = jax.jit(lambda k, x: jnp.where(jax.random.bernoulli(k, 0.8, x.shape), x / 0.8, 0).sum())
    byte = jax.jit(lambda k, x: byte_dropout(k, x, 0.2).sum())
    bits8 = jax.jit(
        lambda k, x: jnp.where(jax.random.bits(k, x.shape, jnp.uint8) >= 51, x, 0).sum()
    )
    return {
        "bernoulli float32": _median_ms(bern, key, x),
        "bytes of 32-bit words": _median_ms(byte, key, x),
        "jax.random.bits uint8": _median_ms(bits8, key, x),
    }


def weight_gradient_forms():
    """ms for the vision projection's bf16 matmuls: the forward, its weight gradient x^T g as
    written, the same in float32, the weight gradient's shape in canonical form, and the form
    `bf16_matmul`'s gradient uses ((g^T x)^T with g^T materialised by `model.transposed`)."""
    from vfjax.ops import transposed

    bf, f32 = jnp.bfloat16, jnp.float32
    k = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(k[0], (4096, 6144)).astype(bf)
    w = jax.random.normal(k[1], (6144, 256)).astype(bf)
    g = jax.random.normal(k[2], (4096, 256)).astype(bf)
    mm = jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=f32))
    wgrad = jax.jit(lambda a, b: jnp.matmul(a.T, b, preferred_element_type=f32))
    wgrad32 = jax.jit(lambda a, b: a.astype(f32).T @ b.astype(f32))
    xt = jnp.asarray(np.ascontiguousarray(np.asarray(x.astype(f32)).T)).astype(bf)
    return {
        "forward x @ w, bf16": _median_ms(mm, x, w),
        "weight gradient x^T @ g, bf16": _median_ms(wgrad, x, g),
        "weight gradient x^T @ g, float32": _median_ms(wgrad32, x, g),
        "same shape canonical [6144,4096] @ g, bf16": _median_ms(mm, xt, g),
        "(g^T x)^T, g^T materialised (vfjax), bf16": _median_ms(
            jax.jit(lambda a, b: jax.lax.optimization_barrier(mm(transposed(b), a)).T), x, g
        ),
    }


def last_token_check(cfg) -> float:
    """Largest difference between the twin's `last_token_only` forward and its full one (eval)."""
    m = cfg.model
    torch.manual_seed(0)
    model = ValueFormerTorch(vars(m)).eval()
    g = torch.Generator().manual_seed(0)
    x = (
        torch.randn(4, m.seq_len, m.n_views * m.view_dim, generator=g),
        torch.randn(4, m.seq_len, m.state_dim, generator=g),
        torch.rand(4, m.seq_len, 2, generator=g),
    )
    with torch.no_grad():
        a, b = model(*x), model(*x, last_token_only=True)
    return max(float((u - v).abs().max()) for u, v in zip(a, b, strict=True))


def bench_torch(cfg, steps, mode, device=None, tf32=False, rows=None):
    """Seconds per training step of the PyTorch twin and the first step's seconds. `mode`:
    eager, bf16 (autocast), eager-last / bf16-last (the last layer for the last token alone),
    compile. `device`: a torch device (default CPU); `tf32`: TF32 matmuls (CUDA only)."""
    device = torch.device("cpu" if device is None else device)
    rows = ROWS if rows is None else rows
    cuda = device.type == "cuda"
    if cuda:  # a process-wide switch, restored on the way out
        tf32_was = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
    try:
        return _bench_torch(cfg, steps, mode, device, rows)
    finally:
        if cuda:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32_was


def _bench_torch(cfg, steps, mode, device, rows):
    run, compile_s = torch_stepper(cfg, mode, device, rows)
    return run(steps) / steps, compile_s


def torch_stepper(cfg, mode, device=None, rows=None):
    """(a function that runs n training steps of the PyTorch twin and returns their seconds,
    the first step's seconds), after one warm step more."""
    device = torch.device("cpu" if device is None else device)
    rows = ROWS if rows is None else rows
    torch.manual_seed(0)
    m = cfg.model
    model = ValueFormerTorch(vars(m) | {}).to(device)
    last = mode.endswith("last")
    if mode == "compile":
        model = torch.compile(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.05)
    B, S, F = cfg.train.batch_size, m.seq_len, m.n_views * m.view_dim
    feats = torch.randn(rows, F, device=device)
    state = torch.randn(rows, m.state_dim, device=device)
    tfeat = torch.rand(rows, 2, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    offsets = torch.arange(1 - S, 1, device=device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def step():
        ends = torch.randint(S, rows, (B,), generator=gen, device=device)
        win = ends[:, None] + offsets
        v = torch.rand(B, device=device, generator=gen)
        vb = (torch.rand(B, device=device, generator=gen) > 0.05).float()
        bf16 = mode.startswith("bf16")
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            v_mc, v_bin = model(feats[win], state[win], tfeat[win], last_token_only=last)
        alpha = torch.clamp((vb == 0).sum() / (vb == 1).sum().clamp(min=1), 0.1, 10.0)
        loss = bce(v_mc.float(), v) + bce(v_bin.float(), vb, pos_weight=alpha)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    model.train()
    t0 = time.perf_counter()
    step()
    sync()
    compile_s = time.perf_counter() - t0
    step()
    sync()

    def run(n: int) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        sync()
        return time.perf_counter() - t0

    return run, compile_s


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument(
        "--compile", action="store_true", help="also time torch.compile (slow cold start)"
    )
    ap.add_argument(
        "--no-flax-dropout",
        action="store_true",
        help="skip the variants with flax's float32 dropout draws (model.dropout_bits=32)",
    )
    ap.add_argument("--features-dtype", default="float16", choices=("float16", "float32"))
    ap.add_argument(
        "--windows-per-draw",
        type=int,
        nargs="*",
        default=[4, 16],
        help="also time train.windows_per_draw=K (windows sharing frames), float32 and bf16",
    )
    ap.add_argument(
        "--interleave",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="also: ROUNDS rounds of the JAX step in auto's precision and the PyTorch twin with "
        "the same last-token lever in the same precision, one after the other in each round; "
        "prints each round's ratio and their median",
    )
    ap.add_argument("--only-interleave", action="store_true", help="skip the table")
    args = ap.parse_args()
    FEATURES_DTYPE[0] = args.features_dtype
    if args.only_interleave:
        print_interleaved(args.interleave or 5, args.steps)
        return
    torch.set_num_threads(max(1, torch.get_num_threads()))
    base = get_config("paper-main")
    B = base.train.batch_size
    print(
        f"devices: {jax.devices()}  torch threads: {torch.get_num_threads()}  "
        f"JAX features held as {args.features_dtype}"
    )
    print(
        f"shapes: batch {B}, seq_len {base.model.seq_len}, features {base.model.n_views} x {base.model.view_dim}"
    )

    results = {}
    peak32 = matmul_peak(jnp.float32)
    peak16 = matmul_peak(jnp.bfloat16)
    print(
        f"jitted 4096^2 matmul peak: float32 {peak32 / 1e9:.0f} GFLOP/s, bf16-in/f32-out {peak16 / 1e9:.0f} GFLOP/s"
    )
    variants = [
        ("jax float32", "float32", 8, 1),
        ("jax bf16 matmuls", "bfloat16", 8, 1),
        ("jax f32, flax drop", "float32", 32, 1),  # dropout from float32 uniforms (nn.Dropout)
        ("jax bf16, flax drop", "bfloat16", 32, 1),
    ]
    for k in args.windows_per_draw:
        variants += [(f"jax f32, {k} win/draw", "float32", 8, k)]
        variants += [(f"jax bf16, {k} win/draw", "bfloat16", 8, k)]
    for name, matmul, bits, k in variants:
        if bits == 32 and args.no_flax_dropout:
            continue
        cfg = override(
            base,
            [f"model.matmul={matmul}", f"model.dropout_bits={bits}", f"train.windows_per_draw={k}"],
        )
        step_s, compile_s, data, trainer, hp = bench_jax(cfg, args.steps)
        flops = step_flops(cfg)
        gather_s = sampling_share(cfg, data, trainer, hp, args.steps)
        peak = peak16 if matmul == "bfloat16" else peak32
        results[name] = B / step_s
        print(
            f"{name:18s} {B / step_s:7.0f} windows/s  (compile {compile_s:.1f} s; "
            f"{flops / B / 1e6:.0f} MFLOP/window; {flops / step_s / 1e9:.0f} GFLOP/s = "
            f"{flops / step_s / peak:.0%} of peak; sampling+gather {gather_s / step_s:.1%} of the step)"
        )
        del data, trainer
    for name, mode in (
        ("torch eager f32", "eager"),
        ("torch eager bf16", "bf16"),
        ("torch f32, last token", "eager-last"),  # the last layer for the last token, as vfjax
        ("torch bf16, last token", "bf16-last"),
        ("torch.compile", "compile"),
    ):
        if mode == "compile" and not args.compile:
            continue
        step_s, compile_s = bench_torch(base, args.steps, mode)
        results[name] = B / step_s
        print(f"{name:18s} {B / step_s:7.0f} windows/s  (first step {compile_s:.1f} s)")
    print(f"torch last-token forward vs the twin's own, max |diff|: {last_token_check(base):.1e}")
    print("one dropout mask, 256 x 16 x 1024:")
    for name, ms in dropout_draws().items():
        print(f"  {name:44s} {ms:6.1f} ms")
    print("the vision projection's matmuls, 4096 x 6144 x 256:")
    for name, ms in weight_gradient_forms().items():
        print(f"  {name:44s} {ms:6.1f} ms")
    paper_torch = max(v for k, v in results.items() if k.startswith("torch") and "last" not in k)
    any_torch = max(v for k, v in results.items() if k.startswith("torch"))
    jax_paper = max(v for k, v in results.items() if k.startswith("jax") and "win/draw" not in k)
    print(f"fastest JAX / fastest PyTorch as the paper's stack: {jax_paper / paper_torch:.2f}x")
    print(
        f"fastest JAX / fastest PyTorch, last-token variants included: {jax_paper / any_torch:.2f}x"
    )
    if args.interleave:
        print_interleaved(args.interleave, args.steps)
    shared = [v for k, v in results.items() if "win/draw" in k]
    if shared:
        print(
            f"fastest JAX with windows sharing frames / the same two: "
            f"{max(shared) / paper_torch:.2f}x, {max(shared) / any_torch:.2f}x"
        )


def print_interleaved(rounds: int, steps: int) -> None:
    from vfjax.ops import matmul_of

    pick = matmul_of("auto")
    mode = "bf16-last" if pick == "bfloat16" else "eager-last"
    cfg = override(get_config("paper-main"), [f"model.matmul={pick}"])
    jax_rate, torch_rate = interleaved(cfg, steps, rounds, mode)
    ratios = [j / t for j, t in zip(jax_rate, torch_rate, strict=True)]
    print(f"interleaved, {rounds} rounds of {steps} steps: JAX {pick} vs PyTorch {mode}")
    for r, (j, t, q) in enumerate(zip(jax_rate, torch_rate, ratios, strict=True)):
        print(f"  round {r}: JAX {j:6.0f}  PyTorch {t:6.0f} windows/s  ratio {q:.2f}x")
    print(
        f"  median ratio {np.median(ratios):.2f}x (range {min(ratios):.2f}x to "
        f"{max(ratios):.2f}x); JAX median {np.median(jax_rate):.0f}, PyTorch "
        f"{np.median(torch_rate):.0f} windows/s"
    )


if __name__ == "__main__":
    main()
