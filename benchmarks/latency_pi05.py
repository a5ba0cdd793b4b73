"""Latency of CF-VLA (NFE 2), shortcut (NFE 2) and pi0.5 flow matching (NFE 10 and 2) on the same pi05 weights,
against LeRobot's own ``PI05Policy`` (NFE 10) sampling the very same module.

Reports, per row and batch size, the action-sampling time (the expert passes after the prefix KV cache is built:
what the paper calls "action sampling latency") and the whole ``predict_action_chunk`` time (prefix + sampling), as
a markdown table, a JSON file (written after every repeat, so a run cut short keeps what it measured) and a PNG.
Rows marked "LeRobot's pass" run the plugin's sampler with the exact shortcuts of ``pi05_fast_paths`` off
(``pi05_read_only_prefix_cache``, ``pi05_reuse_time_conditioning``, ``pi05_drop_prefix_padding``) and the packed
float32 vision tower (``pi05_packed_vision``, oneDNN on a CPU) off: the before/after of those switches; "vision on
MKL" / "packed vision" rows switch only the latter. The prompt is ``--prompt-tokens`` real tokens right-padded to
the tokenizer's 200, as pi0.5's tokenizer pads every prompt; rows with the shortcuts on drop the padding from their
prefix pass, while ``PI05Policy`` and the "LeRobot's pass" rows run all 200 positions (at 200 real tokens there is
nothing to drop). Rows marked "sdpa" run the cached Gemma passes on torch's scaled-dot-product attention
(``pi05_attention=sdpa``, same numbers up to float rounding) instead of the eager kernel LeRobot forces
(``PI05Policy`` sets eager again on every call, so it has no such row). Rows marked "int8 prefix"
(``pi05_int8_prefix``, approximate, CPU) or "vision bf16" (``pi05_vision_dtype=bfloat16``, approximate) run last:
converting the prefix in place cannot be undone, so every float row is timed first, then the prefix is converted and
those rows are timed on the same process and inputs; their actions are compared with the float cf chunk from the
same noise and seed. One run converts one way: the int8 rows by default on a CPU, the vision-bf16 rows by default on
a GPU (``--rows`` picks others).

    python benchmarks/latency_pi05.py --size tiny --device cpu                 # what CI-size machines can run
    python benchmarks/latency_pi05.py --size full --dtype bfloat16 --repeats 3 --threads 2 --prompt-tokens 200
    python benchmarks/latency_pi05.py --size full --device cuda --dtype bfloat16 --batch-sizes 1 8 32
    python benchmarks/latency_pi05.py --size full --dtype-diff                  # bf16 vs fp32 actions, same weights

Random weights unless ``--weights`` names a pi0.5 checkpoint: latency does not depend on the values.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from torch import nn

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES, TINY_SIZES
from lerobot_policy_cfvla.methods import make_method
from lerobot_policy_cfvla.methods.base import ExpertSpec

ROOT = Path(__file__).resolve().parent
PAPER = {"cf_sampling_ms": 7.81, "flow10_sampling_ms": 29.17, "cf_chunk_ms": 49.55, "flow10_chunk_ms": 70.91}
LEROBOT_LABEL = "lerobot PI05Policy"
PLAIN = ", LeRobot's pass"  # label suffix of the rows with the pi05_fast_paths shortcuts off
INT8 = ", int8 prefix"  # label suffix of the rows with pi05_int8_prefix on
VISION_BF16 = ", vision bf16"  # label suffix of the rows with pi05_vision_dtype=bfloat16
# label suffix of the rows with pi05_attention=sdpa; PI05Policy has no such row: its sample_actions and denoise_step
# set the eager kernel again on every call
SDPA = ", sdpa"
UNPACKED = ", vision on MKL"  # pi05_packed_vision off: the float32 tower on PyTorch's default CPU matmul
PACKED = ", packed vision"  # PI05Policy's pass on the module with pi05_packed_vision on
# How a row's prefix is computed: as built, or converted in place after every "float" row ran (one conversion per run)
PHASES = ("float", "vision_bf16", "int8")


class Row(NamedTuple):
    label: str
    method: str | None  # None: LeRobot's own PI05Policy
    nfe: int
    fast: bool  # the pi05_fast_paths shortcuts on
    phase: str = "float"  # one of PHASES
    attention: str = "eager"  # pi05_attention of the row's cached Gemma passes
    # pi05_packed_vision (oneDNN for the float32 tower on a CPU); None: as ``fast``
    packed: bool | None = None

    @property
    def int8(self) -> bool:
        return self.phase == "int8"

    @property
    def packed_vision(self) -> bool:
        return self.fast if self.packed is None else self.packed

    def describe(self) -> dict[str, str | int | bool]:
        """The row's settings, as the report's JSON gives them."""
        return {
            "label": self.label,
            "nfe": self.nfe,
            "fast_paths": self.fast,
            "int8_prefix": self.int8,
            "prefix": self.phase,
            "attention": self.attention,
            "packed_vision": self.packed_vision,
        }


ROWS = {
    "cf2": Row("cf", "cf", 2, True),
    "shortcut2": Row("shortcut", "shortcut", 2, True),
    "flow10": Row("flow", "flow", 10, True),
    "flow2": Row("flow", "flow", 2, True),
    "cf2_plain": Row("cf" + PLAIN, "cf", 2, False),
    "flow10_plain": Row("flow" + PLAIN, "flow", 10, False),
    "lerobot10": Row(LEROBOT_LABEL, None, 10, False),
    "cf2_sdpa": Row("cf" + SDPA, "cf", 2, True, attention="sdpa"),
    # the packed vision tower's before/after, and PI05Policy on it (like for like)
    "cf2_unpacked": Row("cf" + UNPACKED, "cf", 2, True, packed=False),
    "lerobot10_packed": Row(LEROBOT_LABEL + PACKED, None, 10, False, packed=True),
    "cf2_int8": Row("cf" + INT8, "cf", 2, True, phase="int8"),
    "shortcut2_int8": Row("shortcut" + INT8, "shortcut", 2, True, phase="int8"),
    "lerobot10_int8": Row(
        LEROBOT_LABEL + INT8, None, 10, False, phase="int8"
    ),  # like for like with the int8 rows
    "cf2_vbf16": Row("cf" + VISION_BF16, "cf", 2, True, phase="vision_bf16"),
    "shortcut2_vbf16": Row("shortcut" + VISION_BF16, "shortcut", 2, True, phase="vision_bf16"),
    "lerobot10_vbf16": Row(
        LEROBOT_LABEL + VISION_BF16, None, 10, False, phase="vision_bf16"
    ),  # like for like
}


def default_rows(device: str) -> list[str]:
    """Every float row, then the int8 rows on a CPU (PyTorch's int8 kernels are CPU-only), the vision-bf16 ones
    elsewhere; the rows that switch ``pi05_packed_vision`` on a CPU only."""
    cpu = device.startswith("cpu")
    converted = "int8" if cpu else "vision_bf16"
    # the packed tower's before/after rows only differ from cf2 / lerobot10 on a CPU
    return [
        row
        for row, spec in ROWS.items()
        if spec.phase in ("float", converted) and (cpu or spec.packed is None)
    ]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1])
    parser.add_argument("--cameras", type=int, default=1)
    parser.add_argument("--chunk-size", type=int, default=50)
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument(
        "--prompt-tokens",
        type=int,
        default=None,
        help="real prompt tokens, right-padded to pi05_tokenizer_max_length (default: all real, no padding)",
    )
    parser.add_argument(
        "--rows",
        nargs="+",
        choices=list(ROWS),
        default=None,
        help="default: every float row, then the int8 rows on a CPU or the vision-bf16 rows elsewhere",
    )
    parser.add_argument(
        "--kinds",
        nargs="+",
        choices=("sampling", "chunk"),
        default=["sampling", "chunk"],
        help="what to time: action sampling (expert passes on a built prefix cache) and/or the whole chunk",
    )
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument(
        "--flush-denormal",
        action="store_true",
        help="flush denormal floats to zero (CPU; slow paths otherwise)",
    )
    parser.add_argument("--compile", action="store_true", help="pi05_compile_sampler=True")
    parser.add_argument("--weights", default=None, help="pi0.5 checkpoint (hub id or dir) to load")
    parser.add_argument(
        "--dtype-diff",
        action="store_true",
        help="instead of timing: build in float32, sample each cfvla row's chunk, convert to pi0.5's bf16 and sample "
        "again from the same noise; report each bf16 chunk against its own float32 one and against its sampler's "
        "float32 chunk on the default kernels (the tower on MKL) where that row runs; vision-bf16 rows last, after "
        "the tower's cast",
    )
    parser.add_argument(
        "--out", default=None, help="JSON path (default results/latency_<size>_<device>[_<cameras>cam].json)"
    )
    args = parser.parse_args(argv)
    if args.dtype_diff and args.dtype != "float32":
        parser.error("--dtype-diff builds in float32 and converts to bfloat16 itself; leave --dtype out")
    if args.dtype_diff and "chunk" not in args.kinds:
        parser.error(
            "--dtype-diff compares whole chunks (each row encodes its own prefix with its switches); keep 'chunk' "
            "in --kinds"
        )
    args.rows = args.rows or default_rows(args.device)
    converted = sorted({ROWS[row].phase for row in args.rows} - {"float"})
    if len(converted) > 1:
        parser.error(
            f"--rows mixes rows of two prefix conversions ({', '.join(converted)}); a run converts one way, as "
            "neither can be undone: run them in two invocations"
        )
    if "int8" in converted and not args.device.startswith("cpu"):
        parser.error(
            f"the int8 rows run on a CPU only (PyTorch's int8 kernels), not on --device {args.device}"
        )
    return args


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def build_config(args: argparse.Namespace) -> CFVLAConfig:
    sizes = TINY_SIZES if args.size == "tiny" else FULL_SIZES
    inputs = {
        f"observation.images.cam{i}": PolicyFeature(
            FeatureType.VISUAL, (3, sizes.image_size, sizes.image_size)
        )
        for i in range(args.cameras)
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (args.action_dim,))
    return CFVLAConfig(
        backbone="pi05",
        method="cf",
        device=args.device,
        chunk_size=args.chunk_size,
        n_action_steps=args.chunk_size,
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (args.action_dim,))},
        pi05_dtype=args.dtype,
        pi05_compile_sampler=args.compile,
        pi05_weights=args.weights,
        pi05_from_scratch=args.weights is None,  # random weights time the same as trained ones
        force_phase=2,
        push_to_hub=False,
        **{f"pi05_{name}": value for name, value in vars(sizes).items()},
        pi05_tokenizer_max_length=48 if args.size == "tiny" else 200,
    )


def build_policy(args: argparse.Namespace) -> CFVLAPolicy:
    """The cf policy every row samples with; its backbone also gets the shortcut's step-size embedding.

    One module serves every row (cf's variance head and the shortcut's step embedding are only used by their own
    rows), so the rows differ only in their sampler and the machine holds one copy of the weights.
    """
    torch.manual_seed(0)
    with torch.device(args.device):  # build in place: the full size is 4B parameters
        policy = CFVLAPolicy(build_config(args))
    policy = policy.to(args.device).eval()
    backbone = policy.model.backbone
    like = backbone.pi05.time_mlp_in.weight
    width = like.shape[1]
    backbone.step_mlp_in = nn.Linear(width, width, device=like.device, dtype=like.dtype)
    backbone.step_mlp_out = nn.Linear(width, width, device=like.device, dtype=like.dtype)
    backbone.spec = ExpertSpec(log_var_init=backbone.spec.log_var_init, step_size_input=True)
    return policy


def synthetic_batch(
    config: CFVLAConfig, args: argparse.Namespace, batch_size: int
) -> dict[str, torch.Tensor]:
    """A preprocessed batch: images in [0, 1], a right-padded prompt of ``prompt_tokens`` real tokens."""
    g = torch.Generator().manual_seed(0)
    b, length = batch_size, config.pi05_tokenizer_max_length
    real = args.prompt_tokens or length
    batch = {
        key: torch.rand(b, *ft.shape, generator=g)
        for key, ft in config.input_features.items()
        if "images" in key
    }
    batch["observation.state"] = torch.rand(b, args.action_dim, generator=g) * 2 - 1
    batch["observation.language.tokens"] = torch.randint(4, config.pi05_vocab_size, (b, length), generator=g)
    mask = torch.zeros(b, length, dtype=torch.bool)
    mask[:, :real] = True
    batch["observation.language.attention_mask"] = mask
    return {k: v.to(args.device) for k, v in batch.items()}


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(torch.device(device))


# The highest CUDA allocation seen so far (MB): transient_memory_mb resets the allocator's own peak per call.
_CUDA_PEAK_MB = [0.0]


def peak_cuda_mb(device: str) -> float | None:
    """Peak memory the torch allocator held on ``device`` over the run (weights included); None off CUDA."""
    if not device.startswith("cuda"):
        return None
    _CUDA_PEAK_MB[0] = max(_CUDA_PEAK_MB[0], torch.cuda.max_memory_allocated(torch.device(device)) / 2**20)
    return _CUDA_PEAK_MB[0]


def timed(fns: dict, args: argparse.Namespace, on_repeat, memory: dict) -> dict:
    """Milliseconds per call of each function, after ``warmup`` calls; CUDA synchronised.

    The functions take turns in every repeat, so background load on a shared machine hits them alike.
    ``on_repeat(times, done)`` is called after every repeat (partial results). The first warm-up call of each
    function also measures the memory it needs (``transient_memory_mb``, into ``memory``), outside the timing.
    """
    for name, fn in fns.items():
        for warm in range(args.warmup):
            if warm == 0:
                memory[name] = transient_memory_mb(fn, args.device)
            else:
                fn()
        log(f"  warmed up {name}")
    synchronize(args.device)
    times: dict = {name: [] for name in fns}
    for repeat in range(args.repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            synchronize(args.device)
            times[name].append((time.perf_counter() - start) * 1e3)
        on_repeat(times, repeat + 1)
        log(f"  repeat {repeat + 1}/{args.repeats} done")
    return times


def summary(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    return {
        "median": statistics.median(ordered),
        "mean": statistics.fmean(ordered),
        "p90": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))],
        "min": ordered[0],
        "n": len(ordered),
    }


def environment(args: argparse.Namespace) -> dict[str, str | int]:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    if args.device.startswith("cuda"):
        device_name = torch.cuda.get_device_name(torch.device(args.device))
    else:
        device_name = cpu_model() or platform.processor() or platform.machine()
    import lerobot

    return {
        "command": " ".join(["python", *sys.argv]),
        "git_commit": commit + ("+dirty" if dirty else ""),
        "torch": torch.__version__,
        "lerobot": lerobot.__version__,
        "python": platform.python_version(),
        "device_name": device_name,
        "cpu_count": len(__import__("os").sched_getaffinity(0)),
        "torch_threads": torch.get_num_threads(),
    }


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), or "" (``platform.processor()`` is often empty)."""
    try:
        with open("/proc/cpuinfo") as info:
            return next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), "")
    except OSError:
        return ""


def lerobot_pi05_policy(policy: CFVLAPolicy):
    """LeRobot's own ``PI05Policy`` around the very ``PI05Pytorch`` (subclass) module the cfvla rows use.

    Built on the meta device and given the cfvla backbone's module, so no second copy of the weights exists (at full
    size one copy is ~10 GB of RSS in bf16 on a CPU).
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_cfvla.backbones.pi05 import pi05_config

    config = pi05_config(policy.config)
    config.device = "meta"
    with torch.device("meta"):
        wrapper = PI05Policy(config)
    wrapper.model = policy.model.backbone.pi05
    wrapper.config.device = policy.config.device
    return wrapper.eval()


def lerobot_sampling(pi05, context, noise: torch.Tensor, steps: int) -> torch.Tensor:
    """LeRobot's own action sampling: its ``euler_integrate`` over its ``denoise_step`` on the prefix KV cache."""
    from lerobot.policies.common.flow_matching import euler_integrate

    return euler_integrate(
        lambda x, t: pi05.denoise_step(context.prefix_pad_masks, context.past_key_values, x, t), noise, steps
    )


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux: ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    """Resident memory of this process now (Linux ``/proc/self/statm``)."""
    import os

    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def transient_memory_mb(fn, device: str) -> float:
    """Memory one call of ``fn`` needs above what is held before it: CUDA's peak allocation, or on a CPU the peak
    of the resident set sampled every millisecond by a thread (activations, caches, outputs)."""
    import threading

    if device.startswith("cuda"):
        synchronize(device)
        peak_cuda_mb(device)  # keep the run's peak before the allocator's is reset
        cuda = torch.device(device)
        before = torch.cuda.memory_allocated(cuda)
        torch.cuda.reset_peak_memory_stats(cuda)
        fn()
        synchronize(device)
        peak_cuda_mb(device)
        return (torch.cuda.max_memory_allocated(cuda) - before) / 2**20
    before, peak, done = current_rss_mb(), [0.0], threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], current_rss_mb())
            time.sleep(0.001)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        fn()
    finally:
        done.set()
        sampler.join()
    return max(peak[0], current_rss_mb()) - before


def method_config(config: CFVLAConfig, method: str, nfe: int) -> CFVLAConfig:
    """``config`` for one row's sampler: the method's own settings only (cf and mip take no step count)."""
    steps = {"num_inference_steps": nfe} if method in ("flow", "shortcut") else {}
    return replace(config, method=method, force_phase=config.force_phase if method == "cf" else None, **steps)


class Rows:
    """Every row's sampling and whole-chunk call on one module, for one batch size."""

    def __init__(self, policy: CFVLAPolicy, args: argparse.Namespace, batch_size: int) -> None:
        self.policy, self.args = policy, args
        self.backbone = policy.model.backbone
        self.log_var_head = self.backbone.log_var_head
        self.batch = synthetic_batch(policy.config, args, batch_size)
        self.noise = torch.randn(
            batch_size, args.chunk_size, self.backbone.chunk_dim, device=args.device, generator=None
        )
        self.encode()
        self.methods = {
            row: make_method(method_config(policy.config, spec.method, spec.nfe))
            for row, spec in ROWS.items()
            if spec.method is not None
        }
        self.lerobot = lerobot_pi05_policy(policy)

    def use(self, row: str) -> None:
        """Point the shared policy at ``row``'s sampler (and the switches of its pass)."""
        spec = ROWS[row]
        if spec.phase != self.phase:
            raise RuntimeError(f"row {row} needs the {spec.phase} prefix, but it is {self.phase} now")
        self.policy.method = self.methods.get(row, self.methods["flow10"])
        self.backbone.log_var_head = (
            self.log_var_head if spec.method == "cf" else None
        )  # only cf has a variance head
        self.backbone.read_only_prefix_cache = self.backbone.reuse_time_conditioning = spec.fast
        self.backbone.drop_prefix_padding = spec.fast  # compiled sampling keeps the padding (the backbone)
        self.backbone.packed_vision = spec.packed_vision  # oneDNN for the float32 tower on a CPU
        self.backbone.attention = spec.attention

    @property
    def context(self):
        """The prefix cache the fast rows sample from (prompt padding dropped)."""
        return self.contexts[True]

    def encode(self) -> None:
        """Build the prefix caches: padding dropped (fast rows) and kept (LeRobot's pass, ``PI05Policy``); one
        cache serves both when no prompt column is padding in every row."""
        mask = self.batch["observation.language.attention_mask"]
        # compiled sampling keeps the padding whatever the switch says: then one cache serves both as well
        padded = bool((~mask).all(dim=0).any()) and not self.policy.config.pi05_compile_sampler
        self.contexts = {}
        for drop in (True, False) if padded else (True,):
            self.backbone.drop_prefix_padding = drop
            self.contexts[drop] = self.backbone.encode(self.batch)
        self.contexts.setdefault(False, self.contexts[True])

    def sampling(self, row: str):
        self.use(row)
        context = self.contexts[ROWS[row].fast]
        if ROWS[row].method is None:
            return lerobot_sampling(self.backbone.pi05, context, self.noise, ROWS[row].nfe)
        return self.methods[row].sample(self.backbone.expert(context), self.noise, self.policy.trained_steps)

    def chunk(self, row: str) -> torch.Tensor:
        self.use(row)
        if ROWS[row].method is None:
            return self.lerobot.predict_action_chunk(self.batch, noise=self.noise, num_steps=ROWS[row].nfe)
        return self.policy.predict_action_chunk(self.batch, noise=self.noise)

    def actions(self, row: str) -> torch.Tensor:
        """The row's chunk (its sampling output if only sampling is timed) from the shared noise and seed 0 (cf's
        posterior sample), in the real action dims."""
        call = self.chunk if "chunk" in self.args.kinds else self.sampling
        torch.manual_seed(0)
        return call(row)[..., : self.args.action_dim].float()

    @property
    def phase(self) -> str:
        """How the prefix computes now (``PHASES``)."""
        if self.backbone.prefix_is_int8:
            return "int8"
        vision_dtype = self.backbone.pi05.paligemma_with_expert.vision_dtype
        return "vision_bf16" if vision_dtype == torch.bfloat16 else "float"

    def reencode(self) -> None:
        """Rebuild the prefix KV caches (after the prefix was converted)."""
        self.encode()

    def prefix_cache(self, row: str):
        """The prefix KV cache that ``row``'s switches build (its packed tower, attention and padding), built now."""
        self.use(row)
        return self.backbone.encode(self.batch).past_key_values


# Rows whose chunks from the same noise and seed should agree (exact paths: up to float rounding)
AGREEMENT_PAIRS = {
    # on a CPU this one includes the packed tower's rounding; the next compares the same tower path on both
    "flow10_vs_lerobot_max_abs_diff": ("flow10", "lerobot10"),
    "flow10_vs_lerobot_packed_max_abs_diff": ("flow10", "lerobot10_packed"),
    "cf2_fast_vs_plain_max_abs_diff": ("cf2", "cf2_plain"),
    "cf2_sdpa_vs_eager_max_abs_diff": ("cf2", "cf2_sdpa"),
    "cf2_packed_vs_unpacked_max_abs_diff": ("cf2", "cf2_unpacked"),
    "lerobot_packed_vs_unpacked_max_abs_diff": ("lerobot10_packed", "lerobot10"),
}


def ratios_of(by_row: dict[str, dict]) -> dict[str, float]:
    """Median ratios between the rows present (sampling and whole chunk), and the paper's."""
    pairs = {
        "cf2_over_lerobot_pi05": ("cf2", "lerobot10"),
        "shortcut2_over_lerobot_pi05": ("shortcut2", "lerobot10"),
        "flow10_over_lerobot_pi05": ("flow10", "lerobot10"),
        "cf2_over_flow10": ("cf2", "flow10"),
        "cf2_fast_over_plain": ("cf2", "cf2_plain"),
        "cf2_sdpa_over_cf2": ("cf2_sdpa", "cf2"),
        "cf2_sdpa_over_lerobot_pi05": ("cf2_sdpa", "lerobot10"),
        "cf2_over_cf2_unpacked": ("cf2", "cf2_unpacked"),
        "cf2_unpacked_over_lerobot_pi05": ("cf2_unpacked", "lerobot10"),
        "cf2_over_lerobot_pi05_packed": ("cf2", "lerobot10_packed"),
        "lerobot_pi05_packed_over_lerobot_pi05": ("lerobot10_packed", "lerobot10"),
        "flow10_fast_over_plain": ("flow10", "flow10_plain"),
        "cf2_int8_over_lerobot_pi05": ("cf2_int8", "lerobot10"),
        "shortcut2_int8_over_lerobot_pi05": ("shortcut2_int8", "lerobot10"),
        "cf2_int8_over_cf2": ("cf2_int8", "cf2"),
        "cf2_int8_over_lerobot_pi05_int8": ("cf2_int8", "lerobot10_int8"),
        "lerobot_pi05_int8_over_lerobot_pi05": ("lerobot10_int8", "lerobot10"),
        "cf2_vbf16_over_lerobot_pi05": ("cf2_vbf16", "lerobot10"),
        "shortcut2_vbf16_over_lerobot_pi05": ("shortcut2_vbf16", "lerobot10"),
        "cf2_vbf16_over_cf2": ("cf2_vbf16", "cf2"),
        "cf2_vbf16_over_lerobot_pi05_vbf16": ("cf2_vbf16", "lerobot10_vbf16"),
        "lerobot_pi05_vbf16_over_lerobot_pi05": ("lerobot10_vbf16", "lerobot10"),
    }
    ratios = {}
    for name, (a, b) in pairs.items():
        if a in by_row and b in by_row:
            for kind in ("sampling", "chunk"):
                if f"{kind}_ms" not in by_row[a]:
                    continue
                ratios[f"{kind}_{name}"] = (
                    by_row[a][f"{kind}_ms"]["median"] / by_row[b][f"{kind}_ms"]["median"]
                )
    ratios["paper_sampling_cf2_over_flow10"] = PAPER["cf_sampling_ms"] / PAPER["flow10_sampling_ms"]
    ratios["paper_chunk_cf2_over_flow10"] = PAPER["cf_chunk_ms"] / PAPER["flow10_chunk_ms"]
    return ratios


TARGETS = {
    "sampling_cf2_over_lerobot_pi05": 0.20,
    "chunk_cf2_over_lerobot_pi05": 0.65,
    "chunk_cf2_int8_over_lerobot_pi05_int8": 0.65,  # like for like: both with the approximate int8 prefix
    "chunk_cf2_vbf16_over_lerobot_pi05_vbf16": 0.65,  # like for like: both with the vision tower in bf16
}
# not targets (a converted cf against PI05Policy as it ships): how much faster than LeRobot's own pi0.5 it is
REPORTED = {
    "chunk_cf2_int8_over_lerobot_pi05": "int8 cf against LeRobot's float pi0.5",
    "chunk_cf2_vbf16_over_lerobot_pi05": "cf with a bf16 vision tower against LeRobot's pi0.5, whose tower is float32",
}


def default_out(args: argparse.Namespace) -> Path:
    cameras = "" if args.cameras == 1 else f"_{args.cameras}cam"
    kind = "_dtype_diff" if args.dtype_diff else ""
    return ROOT / "results" / f"latency_{args.size}_{args.device.split(':')[0]}{cameras}{kind}.json"


def cache_difference(reference, other) -> dict[str, float]:
    """Relative L2 difference of two prefix KV caches over every layer, keys and values apart."""
    sums = {"keys": [0.0, 0.0], "values": [0.0, 0.0]}
    for (keys, values, _), (other_keys, other_values, _) in zip(reference, other, strict=True):
        for name, a, b in (("keys", keys, other_keys), ("values", values, other_values)):
            sums[name][0] += float((a.float() - b.float()).pow(2).sum())
            sums[name][1] += float(a.float().pow(2).sum())
    return {name: (diff / norm) ** 0.5 for name, (diff, norm) in sums.items()}


def packed_vision_difference(
    rows: Rows, on: torch.Tensor, off: torch.Tensor
) -> dict[str, float | dict[str, float]]:
    """What ``pi05_packed_vision`` changes, on against off: cf's chunk (``on`` / ``off``, ``rows.actions`` of ``cf2``
    and ``cf2_unpacked``) and its prefix KV cache."""
    difference = on - off
    layers = rows.backbone._packed_linears
    return {
        "layers": len(layers),
        "layers_holding_a_packed_copy": sum("_packed" in layer.__dict__ for layer in layers),
        "cf2_max_abs": float(difference.abs().max()),
        "cf2_mean_abs": float(difference.abs().mean()),
        "cf2_relative_l2": float(difference.norm() / off.norm()),
        "cf2_action_std": float(off.std()),
        "prefix_cache_relative_l2": cache_difference(
            rows.prefix_cache("cf2_unpacked"), rows.prefix_cache("cf2")
        ),
    }


def measure(rows: Rows, names: list[str], report: dict, write) -> None:
    """Time ``names`` (taking turns) at ``rows``' batch size; results, ratios and agreement go into ``report``."""
    args, batch_size = rows.args, int(rows.noise.shape[0])
    fns = {}
    for row in names:
        if "sampling" in args.kinds:
            fns[("sampling", row)] = lambda row=row: rows.sampling(row)
        if "chunk" in args.kinds:
            fns[("chunk", row)] = lambda row=row: rows.chunk(row)
    memory: dict = {}

    def on_repeat(times: dict, done: int) -> None:
        results = [r for r in report["results"] if not (r["batch_size"] == batch_size and r["row"] in names)]
        for row in names:
            results.append(
                {
                    "row": row,
                    "method": ROWS[row].label,
                    **{k: v for k, v in ROWS[row].describe().items() if k != "label"},
                    "batch_size": batch_size,
                    **{f"{kind}_ms": summary(times[(kind, row)]) for kind in args.kinds},
                }
            )
        report["results"] = results
        by_row = {r["row"]: r for r in results if r["batch_size"] == batch_size}
        report["ratios"][str(batch_size)] = ratios_of(by_row)
        report["peak_rss_mb"] = peak_rss_mb()
        report["peak_cuda_mb"] = peak_cuda_mb(args.device)
        write(report)

    timed(fns, args, on_repeat, memory)
    report["memory_mb"].setdefault(str(batch_size), {}).update(
        {f"{kind}_{row}": mb for (kind, row), mb in memory.items()}
    )
    agreement = report["agreement"].setdefault(str(batch_size), {})
    # each row's chunk from the shared noise and seed, computed once here
    chunks: dict[str, torch.Tensor] = {}

    def chunk(row: str) -> torch.Tensor:
        if row not in chunks:
            chunks[row] = rows.actions(row)
        return chunks[row]

    for name, (a, b) in AGREEMENT_PAIRS.items():
        if {a, b} <= set(names):
            agreement[name] = float((chunk(a) - chunk(b)).abs().max())
    if {"cf2", "cf2_unpacked"} <= set(names):
        difference = packed_vision_difference(rows, chunk("cf2"), chunk("cf2_unpacked"))
        report.setdefault("packed_vision", {})[str(batch_size)] = difference
    threads = torch.get_num_threads()
    for row in ("cf2_unpacked", "lerobot10"):
        if row in names and threads > 1:
            # The same path on one thread: how far a change of float32 summation order alone moves the chunk (the
            # yardstick for the exact switches' differences, which are of that kind)
            on_all = chunk(row)
            torch.set_num_threads(1)
            try:
                agreement[f"{row}_1_vs_{threads}_threads_max_abs_diff"] = float(
                    (rows.actions(row) - on_all).abs().max()
                )
            finally:
                torch.set_num_threads(threads)
    rows.use(names[0])
    write(report)


@torch.no_grad()
def run(args: argparse.Namespace, write=None) -> dict:
    """Time every row at every batch size; ``write(report)`` is called with the partial report as it grows."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.flush_denormal:
        torch.set_flush_denormal(True)
    started = time.perf_counter()
    policy = build_policy(args)
    build_s = time.perf_counter() - started
    log(f"built pi05 {args.size} in {build_s:.0f} s; peak RSS {peak_rss_mb():.0f} MB")
    report: dict = {
        "settings": {
            **vars(args),
            "parameters": sum(p.numel() for p in policy.parameters()),
            "build_s": build_s,
            "rows": {row: ROWS[row].describe() for row in args.rows},
            "lerobot_row": "LeRobot's PI05Policy.predict_action_chunk (sampling: its euler_integrate over "
            "denoise_step) run on the cfvla rows' own PI05Pytorch subclass module, one copy of the weights",
            "note": "rows sample repeatedly from one observation, as a robot does; the fast rows' AdaRMS projections "
            "are computed on the warm-up call and reused after (pi05_reuse_time_conditioning)",
        },
        "environment": environment(args),
        "results": [],
        "ratios": {},
        "agreement": {},
        "memory_mb": {},
        "complete": False,
    }
    write = write or (lambda report: None)
    float_rows = [row for row in args.rows if ROWS[row].phase == "float"]
    converted_rows = [row for row in args.rows if ROWS[row].phase != "float"]
    rows_of: dict[int, Rows] = {}
    for batch_size in args.batch_sizes:
        log(f"batch {batch_size}: encoding")
        rows_of[batch_size] = Rows(policy, args, batch_size)
        contexts = rows_of[batch_size].contexts
        report["settings"]["prefix_tokens"] = int(contexts[False].prefix_pad_masks.shape[1])  # LeRobot's
        report["settings"]["prefix_tokens_fast_rows"] = int(contexts[True].prefix_pad_masks.shape[1])
        if float_rows:
            measure(rows_of[batch_size], float_rows, report, write)
    if converted_rows:
        measure_converted(policy, rows_of, converted_rows, report, write)
    report["peak_rss_mb"] = peak_rss_mb()
    report["peak_cuda_mb"] = peak_cuda_mb(args.device)
    report["complete"] = True
    write(report)
    return report


CONVERSIONS = {  # phase: (report key, what converts the prefix in place and returns how much it converted)
    "int8": ("int8_prefix", lambda backbone: {"converted_linear_layers": backbone.quantize_prefix()}),
    "vision_bf16": (
        "vision_bf16",
        lambda backbone: {"converted_parameters": vision_to_bfloat16(backbone.pi05.paligemma_with_expert)},
    ),
}


def vision_to_bfloat16(module: nn.Module) -> int:
    """``pi05_vision_dtype=bfloat16`` on a built module: its vision tower and projector in bf16; how many weights."""
    module.vision_to(torch.bfloat16)
    return sum(p.numel() for p in module.vision_parameters())


def measure_converted(policy: CFVLAPolicy, rows_of: dict, names: list[str], report: dict, write) -> None:
    """Convert the prefix in place (``names``' phase), time ``names``, and compare their cf chunk and prefix KV
    cache with the float ones from the same noise and seed."""
    phase = ROWS[names[0]].phase
    key, convert = CONVERSIONS[phase]
    cf_row = next(row for row, spec in ROWS.items() if spec.phase == phase and spec.method == "cf")
    reference = {b: rows.actions("cf2") for b, rows in rows_of.items()}
    float_caches = {b: rows.context.past_key_values for b, rows in rows_of.items()}
    rss_before = current_rss_mb()
    started = time.perf_counter()
    converted = convert(policy.model.backbone)
    report[key] = {
        **converted,
        "conversion_s": time.perf_counter() - started,
        "rss_before_mb": rss_before,
        "rss_after_mb": current_rss_mb(),
        "action_difference": {},
        "prefix_cache_relative_l2": {},
    }
    log(
        f"prefix converted ({phase}): {converted}; RSS {rss_before:.0f} -> {report[key]['rss_after_mb']:.0f} MB"
    )
    for batch_size, rows in rows_of.items():
        rows.reencode()
        measure(rows, names, report, write)
        difference = rows.actions(cf_row) - reference[batch_size]
        report[key]["prefix_cache_relative_l2"][str(batch_size)] = cache_difference(
            float_caches[batch_size], rows.context.past_key_values
        )
        report[key]["action_difference"][str(batch_size)] = {
            f"{cf_row}_vs_cf2_max_abs": float(difference.abs().max()),
            f"{cf_row}_vs_cf2_mean_abs": float(difference.abs().mean()),
            "cf2_relative_l2": float(difference.norm() / reference[batch_size].norm()),
            "cf2_action_std": float(reference[batch_size].std()),
        }
        write(report)


def to_pi05_bfloat16(module: nn.Module) -> None:
    """Cast to bf16 exactly the parameters pi0.5's bf16 mode keeps in bf16, leaving the fp32 ones untouched.

    LeRobot's own ``to_bfloat16_for_selected_params`` casts everything and then back, which would round the
    vision tower and norms too. Which parameters are bf16 is read off a bf16 build on the meta device.
    """
    from lerobot_policy_cfvla.backbones.pi05_network import SizedPaliGemmaWithExpert

    with torch.device("meta"):
        reference = SizedPaliGemmaWithExpert(module.sizes, precision="bfloat16")
    in_bf16 = {name for name, p in reference.named_parameters() if p.dtype == torch.bfloat16}
    for name, parameter in module.named_parameters():
        if name in in_bf16:
            parameter.data = parameter.data.to(torch.bfloat16)


def action_difference(actions: torch.Tensor, reference: torch.Tensor) -> dict[str, float]:
    """How far ``actions`` lie from ``reference`` (same noise and seed): max and mean absolute, relative L2."""
    difference = actions - reference
    return {
        "max_abs_diff": float(difference.abs().max()),
        "mean_abs_diff": float(difference.abs().mean()),
        "relative_l2": float(difference.norm() / reference.norm()),
    }


def dtype_diff_rows(rows: list[str]) -> list[str]:
    """The rows ``--dtype-diff`` compares: cfvla's fast rows, the float-prefix ones first (with the float twin of
    every vision-bf16 row), then the vision-bf16 ones (the cast cannot be undone)."""
    chosen = [row for row in rows if ROWS[row].method is not None and ROWS[row].fast]
    float_rows = [row for row in chosen if ROWS[row].phase == "float"]
    float_rows += [
        twin
        for row in chosen
        if ROWS[row].phase == "vision_bf16" and (twin := float_twin(row)) not in float_rows
    ]
    return float_rows + [row for row in chosen if ROWS[row].phase == "vision_bf16"]


def float_twin(row: str) -> str:
    """The float-prefix row that ``row`` converts (``cf2_vbf16`` -> ``cf2``); a float row is its own twin."""
    spec = ROWS[row]
    if spec.phase == "float":
        return row
    return next(
        name
        for name, other in ROWS.items()
        if other.phase == "float" and other._replace(label="", phase="") == spec._replace(label="", phase="")
    )


def dtype_reference_row(row: str, compared: list[str]) -> str | None:
    """The float32 chunk a bf16 row is also held against: the same sampler's on PyTorch's default kernels (the
    tower on MKL: ``cf2_unpacked`` for the cf rows) when such a row runs, so that bf16 paths which differ only in
    float32 summation order (the packed tower) or in the tower's precision (the cast) are weighed from one answer."""
    spec = ROWS[row]
    return next(
        (
            name
            for name in compared
            if ROWS[name].phase == "float"
            and not ROWS[name].packed_vision
            and (ROWS[name].method, ROWS[name].nfe) == (spec.method, spec.nfe)
        ),
        None,
    )


@torch.no_grad()
def dtype_diff(args: argparse.Namespace) -> dict:
    """bf16 vs fp32 actions on the same weights and noise: sample in fp32, convert to pi0.5's bf16, sample again.

    Each bf16 row is compared with its own (float twin's) fp32 chunk and, where one runs, with its sampler's fp32
    chunk on the default kernels (``dtype_reference_row``); every bf16 prefix KV cache with one float32 cache on
    the default kernels. Vision-bf16 rows run last, after the tower is cast in place.
    """
    if args.threads:
        torch.set_num_threads(args.threads)
    compared = dtype_diff_rows(args.rows)
    if not compared:
        raise SystemExit(
            f"--dtype-diff compares cfvla's fast rows on the float or the bf16-vision prefix; none of {args.rows} "
            "is one (the int8 and PI05Policy rows are not compared; try --rows cf2 cf2_unpacked)"
        )
    policy = build_policy(args)
    log("built in float32")
    rows = Rows(policy, args, args.batch_sizes[0])
    float_rows = [row for row in compared if ROWS[row].phase == "float"]
    # seeded (cf's posterior sample draws noise), in the real action dims
    fp32 = {row: rows.actions(row) for row in float_rows}
    references = {row: dtype_reference_row(row, compared) for row in compared}
    cache_row = next((row for row in float_rows if not ROWS[row].packed_vision), float_rows[0])
    reference_cache = rows.prefix_cache(cache_row)
    to_pi05_bfloat16(policy.model.backbone.pi05.paligemma_with_expert)
    log("converted to bfloat16")
    rows.reencode()  # the prefix cache is bf16 now
    diffs, caches = {}, {}
    for row in compared:
        if ROWS[row].phase != rows.phase:
            vision_to_bfloat16(policy.model.backbone.pi05.paligemma_with_expert)
            log("vision tower cast to bfloat16")
            rows.reencode()
        bf16, own = rows.actions(row), fp32[float_twin(row)]
        diffs[row] = {**action_difference(bf16, own), "fp32_action_std": float(own.std())}
        if references[row] is not None:
            diffs[row]["against_reference"] = action_difference(bf16, fp32[references[row]])
        caches[row] = cache_difference(reference_cache, rows.prefix_cache(row))
        log(f"  {row}: {diffs[row]}; prefix cache {caches[row]}")
    return {
        "settings": {
            **vars(args),
            "weights_note": "random weights unless --weights" if not args.weights else "",
        },
        "environment": environment(args),
        "dtype_diff": diffs,
        "reference_rows": {row: ref for row, ref in references.items() if ref is not None},
        # a float32 row against its float32 reference: what reordering float32 sums alone changes (the packed tower)
        "fp32_against_reference": {
            row: action_difference(fp32[row], fp32[ref])
            for row, ref in references.items()
            if row in fp32 and ref not in (None, row)
        },
        "prefix_cache_reference_row": cache_row,
        # the first compared row's bf16 prefix cache (with --rows cf2 ...: the default path) against the float32 cache
        # of prefix_cache_reference_row (before 2026-12-25: against the first row's own float32 cache)
        "prefix_cache_relative_l2": caches[compared[0]],
        "prefix_cache_relative_l2_by_row": caches,
        "peak_rss_mb": peak_rss_mb(),
        "peak_cuda_mb": peak_cuda_mb(args.device),
        "complete": True,
    }


def table(report: dict) -> str:
    lines = [
        "| method | NFE | batch | action sampling ms (median / p90) | predict_action_chunk ms (median / p90) | "
        "memory MB (sampling / chunk) | repeats |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]

    def cell(times: dict | None) -> str:
        return "-" if times is None else f"{times['median']:.2f} / {times['p90']:.2f}"

    for r in report["results"]:
        memory = report["memory_mb"].get(str(r["batch_size"]), {})
        used = [memory.get(f"{kind}_{r['row']}") for kind in ("sampling", "chunk")]
        used = " / ".join("-" if mb is None else f"{mb:.0f}" for mb in used)
        repeats = (r.get("sampling_ms") or r.get("chunk_ms"))["n"]
        lines.append(
            f"| {r['method']} | {r['nfe']} | {r['batch_size']} | {cell(r.get('sampling_ms'))} | "
            f"{cell(r.get('chunk_ms'))} | {used} | {repeats} |"
        )
    lines.append("")
    for batch_size, ratios in report["ratios"].items():
        parts = [f"{name} {value:.3f}" for name, value in ratios.items()]
        lines.append(f"batch {batch_size} ratios (medians): " + ", ".join(parts))
        for name, target in TARGETS.items():
            if name in ratios:
                verdict = "met" if ratios[name] <= target else "MISSED"
                lines.append(f"- target {name} <= {target}: {ratios[name]:.3f} ({verdict})")
        for name, what in REPORTED.items():
            if name in ratios:
                lines.append(f"- {name}: {ratios[name]:.3f} (not a target: {what})")
    for batch_size, agreement in report["agreement"].items():
        parts = [f"{name} {value:.2e}" for name, value in agreement.items()]
        lines.append(f"batch {batch_size} same-chunk agreement: " + ", ".join(parts))
    for batch_size, diff in report.get("packed_vision", {}).items():
        cache = diff["prefix_cache_relative_l2"]
        lines.append(
            f"batch {batch_size} pi05_packed_vision on vs off: cf chunk max abs {diff['cf2_max_abs']:.2e}, mean abs "
            f"{diff['cf2_mean_abs']:.2e}, relative L2 {diff['cf2_relative_l2']:.2e} (action std "
            f"{diff['cf2_action_std']:.2f}); prefix KV cache relative L2 keys {cache['keys']:.2e}, values "
            f"{cache['values']:.2e}"
        )
    for phase, (key, _) in CONVERSIONS.items():
        converted = report.get(key)
        if not converted:
            continue
        what = ", ".join(f"{k} {v}" for k, v in converted.items() if k.startswith("converted_"))
        lines.append(
            f"{phase} prefix: {what}, converted in {converted['conversion_s']:.1f} s, "
            f"RSS {converted['rss_before_mb']:.0f} -> {converted['rss_after_mb']:.0f} MB"
        )
        for batch_size, diff in converted["prefix_cache_relative_l2"].items():
            lines.append(
                f"batch {batch_size} {phase} vs float prefix KV cache, relative L2: keys {diff['keys']:.2e}, "
                f"values {diff['values']:.2e}"
            )
        for batch_size, diff in converted["action_difference"].items():
            max_abs, mean_abs = (
                value for name, value in diff.items() if name.endswith(("_max_abs", "_mean_abs"))
            )
            lines.append(
                f"batch {batch_size} {phase} vs float cf chunk (same noise and seed): max abs {max_abs:.2e}, "
                f"mean abs {mean_abs:.2e}, relative L2 {diff['cf2_relative_l2']:.2e} "
                f"(action std {diff['cf2_action_std']:.2f})"
            )
    cuda = report.get("peak_cuda_mb")
    lines.append(
        (f"peak GPU memory {cuda:.0f} MB (torch's allocator, weights included); " if cuda is not None else "")
        + f"peak host RSS {report.get('peak_rss_mb', 0):.0f} MB (one process, one copy of the weights for every "
        "row); " + ("complete" if report["complete"] else "PARTIAL: the run stopped early")
    )
    return "\n".join(lines)


def plot(report: dict, path: Path) -> None:
    """Latency vs NFE (fast rows and LeRobot's) and the whole-chunk split into prefix and sampling, batch 1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batch_size = min(r["batch_size"] for r in report["results"])
    results = [r for r in report["results"] if r["batch_size"] == batch_size]
    if "sampling_ms" not in results[0]:
        return  # the plot needs the sampling times
    with_chunk = "chunk_ms" in results[0]
    fig, axes = plt.subplots(1, 2 if with_chunk else 1, figsize=(11 if with_chunk else 6, 4), squeeze=False)
    left = axes[0][0]
    for r in results:
        marker = "s" if ROWS[r["row"]].method is None else ("x" if not r["fast_paths"] else "o")
        left.scatter(
            r["nfe"], r["sampling_ms"]["median"], marker=marker, s=60, label=f"{r['method']} NFE {r['nfe']}"
        )
    left.set(xlabel="NFE (expert passes)", ylabel="action sampling ms (median)", title=f"batch {batch_size}")
    left.legend(fontsize=7)
    if with_chunk:  # the whole chunk split into the prefix and the sampling
        right = axes[0][1]
        names = [f"{r['method']}\nNFE {r['nfe']}" for r in results]
        sampling = [r["sampling_ms"]["median"] for r in results]
        prefix = [max(r["chunk_ms"]["median"] - r["sampling_ms"]["median"], 0.0) for r in results]
        right.bar(names, prefix, label="prefix (chunk - sampling)")
        right.bar(names, sampling, bottom=prefix, label="action sampling")
        right.set(ylabel="predict_action_chunk ms (median)", title="whole chunk")
        right.tick_params(axis="x", labelsize=6)
        right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    out = Path(args.out) if args.out else default_out(args)
    out.parent.mkdir(parents=True, exist_ok=True)

    def write(report: dict) -> None:
        # write-then-rename: a run killed mid-write keeps the previous complete file
        partial = out.with_suffix(".json.tmp")
        partial.write_text(json.dumps(report, indent=2) + "\n")
        os.replace(partial, out)
        if report.get("results"):
            out.with_suffix(".md").write_text(table(report) + "\n")

    if args.dtype_diff:
        report = dtype_diff(args)
        write(report)
        print(json.dumps(report["dtype_diff"], indent=2))
        return
    report = run(args, write)
    settings = report["settings"]
    print(
        f"pi05 {args.size} ({settings['parameters'] / 1e6:.1f}M parameters, {settings['prefix_tokens']} prefix "
        f"tokens) on {report['environment']['device_name']}, {args.dtype}, chunk {args.chunk_size}, "
        f"{args.repeats} repeats"
    )
    print(table(report))
    plot(report, out.with_suffix(".png"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
