"""Kernels tuned for XLA's CPU backend: bf16 matmuls on its fast path, byte dropout.

Exact replacements for `x @ w` (bf16 inputs, float32 accumulation) and for flax's dropout draw,
kept apart from the network (`vfjax.model`) so that the model reads as the paper's
architecture and the backend-specific forms are in one place (docs/benchmarks.md measures each).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from vfjax.config import MATMUL_ENV, Config, matmul_env

# CPU instructions with which XLA's bf16-in/f32-out dot beats float32 (AMX tiles; AVX-512 BF16's
# dot products): docs/benchmarks.md has both kinds of machine measured.
FAST_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def pick_matmul(backend: str, cpu_flags, compute_capability=None) -> tuple[str, str]:
    """(the training matmul for `model.matmul=auto`, why): a capability check, no measurement.

    bfloat16 on TPUs, on CUDA GPUs of compute capability 8.0 or more (Ampere's bf16 tensor
    cores; older ones emulate bf16), on ROCm GPUs, and on CPUs with one of
    `FAST_BF16_CPU_FLAGS`; float32 elsewhere (a CPU with AVX-512 alone ran bf16 matmuls at
    two thirds of float32's speed)."""
    if backend == "tpu":
        return "bfloat16", "a TPU"
    if backend in ("gpu", "cuda"):
        try:
            major = int(str(compute_capability).split(".")[0])
        except ValueError:
            major = 0
        if major >= 8:
            return "bfloat16", f"a CUDA GPU of compute capability {compute_capability}"
        return "float32", f"a CUDA GPU of compute capability {compute_capability} (bf16 from 8.0)"
    if backend == "rocm":
        return "bfloat16", "a ROCm GPU"
    fast = [f for f in FAST_BF16_CPU_FLAGS if f in set(cpu_flags)]
    if fast:
        return "bfloat16", f"the CPU has {fast[0]}"
    return "float32", "the CPU has neither " + " nor ".join(FAST_BF16_CPU_FLAGS)


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags (Linux's /proc/cpuinfo; empty elsewhere)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


@functools.cache
def _machine_matmul() -> tuple[str, str]:
    device = jax.devices()[0]
    backend = jax.default_backend()
    # jax names ROCm's backend "gpu" too; its platform version says which it is.
    version = str(getattr(getattr(device, "client", None), "platform_version", "")).lower()
    if backend == "gpu":
        backend = "rocm" if "rocm" in version else "cuda"
    return pick_matmul(backend, cpu_flags(), getattr(device, "compute_capability", None))


def machine_matmul() -> tuple[str, str]:
    """(what `model.matmul=auto` trains with here, why): `VFJAX_MATMUL` when set, else
    `pick_matmul` for the default device."""
    env = matmul_env()
    if env:
        return env, f"{MATMUL_ENV}={env}"
    return _machine_matmul()


def full_precision():
    """The context inference is traced in: float32 matmuls at full precision. On a CPU float32
    is float32 already; on GPUs JAX's default float32 matmul is TF32 and on TPUs one bf16 pass,
    and the served twin runs its head in float32 without TF32."""
    return jax.default_matmul_precision("highest")


def matmul_of(name: str) -> str:
    """The concrete matmul ("float32" or "bfloat16") of a `model.matmul` value."""
    return machine_matmul()[0] if name == "auto" else name


def training_config(cfg: Config, as_trained: str | None = None) -> tuple[Config, str]:
    """`cfg` with `model.matmul` concrete (auto resolved), and a line saying which and why.
    `as_trained`: what a resumed run's auto picked where it started, kept."""
    if cfg.model.matmul == "auto":
        if as_trained is not None:
            pick, why = as_trained, "as the run started"
        else:
            pick, why = machine_matmul()
        why = f"model.matmul=auto: {why}"
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul=pick))
    else:
        pick, why = cfg.model.matmul, f"model.matmul={cfg.model.matmul}"
    rest = "; validation, prediction and export in float32" if pick != "float32" else ""
    return cfg, f"training matmuls in {pick} ({why}){rest}"


@jax.custom_vjp
def bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """`x @ w` with bfloat16 inputs and float32 accumulation, forward and backward.

    Plain `dtype=bfloat16` layers run bf16-in/bf16-out matmuls, which take a slow path on these
    CPUs; bf16-in/f32-out ones use the AMX units. The custom gradient keeps the backward matmuls
    on the same fast path (docs/benchmarks.md).
    """
    return _bf16_dot(x, w)


def _bf16_dot(x, w):
    bf = jnp.bfloat16
    return jnp.matmul(x.astype(bf), w.astype(bf), preferred_element_type=jnp.float32)


def _bf16_fwd(x, w):
    return _bf16_dot(x, w), (x, w)


def transposed(a: jax.Array) -> jax.Array:
    """`a.T` of a 2-D array, materialised row-major on a CPU.

    XLA's CPU backend runs a bf16-in/f32-out dot on its fast path (YNNPACK, the AMX units) only
    when both operands are in canonical form; given `a.T` it folds the transpose into the dot's
    dimension numbers and then widens both operands to float32 instead (a weight gradient
    `x^T g` of the vision projection: 80-89 ms against 20 ms with this). An index gather is a
    transpose XLA does not fold; elsewhere the plain transpose is kept.
    """
    n, d = a.shape
    if jax.default_backend() != "cpu" or n * d >= 2**31:  # int32 indices (x64 is off)
        return a.T
    i = jax.lax.optimization_barrier(jnp.arange(n * d, dtype=jnp.int32))
    return a.reshape(-1)[(i % n) * d + i // n].reshape(d, n)


def _bf16_bwd(res, g):
    x, w = res
    bf = jnp.bfloat16
    gx = _bf16_dot(g, transposed(w.astype(bf)))
    x2 = x.reshape(-1, x.shape[-1]).astype(bf)
    g2 = g.reshape(-1, g.shape[-1]).astype(bf)
    # Transpose the narrower operand: x^T g, or (g^T x)^T with the final (small) transpose
    # kept out of the dot behind a barrier.
    if x2.shape[1] <= g2.shape[1]:
        gw = _bf16_dot(transposed(x2), g2)
    else:
        gw = jax.lax.optimization_barrier(_bf16_dot(transposed(g2), x2)).T
    return gx.astype(x.dtype), gw.astype(w.dtype)


bf16_matmul.defvjp(_bf16_fwd, _bf16_bwd)


def byte_dropout(key: jax.Array, x: jax.Array, rate: float) -> jax.Array:
    """Inverted dropout whose decisions are bytes: four from each 32-bit threefry word.

    Flax's `nn.Dropout` draws one float32 uniform per element (one threefry call each), which
    at the paper's shapes is a sixth to a third of a training step on a CPU. Here one is dropped
    where its byte is below `round(rate * 256)`: the rate is rounded to k / 256 (0.2 -> 51 / 256
    = 0.1992, 0.4 -> 0.3984) and the kept values are scaled by the exact 1 / keep probability,
    so the expectation is unchanged. Threefry is counter-based, so under `vmap` each member's
    mask equals its single run's.
    """
    threshold = round(rate * 256)
    if threshold == 0:
        return x
    keep = 1.0 - threshold / 256.0
    n = x.size
    words = jax.random.bits(key, (-(-n // 4),), jnp.uint32)
    b = jax.lax.bitcast_convert_type(words, jnp.uint8).reshape(-1)[:n].reshape(x.shape)
    return jnp.where(b >= threshold, x / jnp.asarray(keep, x.dtype), jnp.zeros_like(x))
