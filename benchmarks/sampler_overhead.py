"""What value-guided sampling costs over one policy call, as ratios measured in one process.

1. Diffusion Policy: best-of-10 through ``DiffusionAdapter`` (observation encoder once, the U-Net on
   10 rows) against one LeRobot ``predict_action_chunk`` call, both with their pre/post processors.
2. SmolVLA: best-of-10 with the shared prefix (the VLM once, its KV cache repeated for 10 denoising
   runs in one batch) and by naive batch repetition, against one ``predict_action_chunk`` call.
3. GR00T N1.7 through LeRobot's ``lerobot.policies.groot`` (``--policy groot``): best-of-10 with the
   shared prefix (Qwen3-VL backbone + ``_encode_features`` once, the DiT action head on 10 repeated
   feature rows) and by naive repetition of the observation, against one ``predict_action_chunk``.
4. The critic's scoring time for 10 chunks (2 Q heads x 4 x 512, H = 16, A = 7) on CPU.

The SmolVLA measured is SmolVLA's own architecture at SmolVLM2-500M's sizes with random weights
(``load_vlm_weights=False`` on a local config folder: text 960 wide, 15 heads / 5 KV heads,
intermediate 2560, 16 of its 32 layers kept as SmolVLA does; SigLIP vision 768 wide, 12 layers,
patch 16 at 512 px, pixel-shuffle 4 -> 64 image tokens; action expert at 0.75 width, cross-attention
with self-attention every 2nd layer, chunk 50, 10 Euler steps). Its VLM-to-expert parameter ratio
is therefore SmolVLA's by construction; the script prints both counts. ``--smolvla-scale 0.5``
halves every width (same ratio, ~4x less compute) for a quicker run. Weights are random: timings do
not depend on their values.

The GR00T measured has N1.7's layer counts (16 Qwen3-VL text layers as ``select_layer`` keeps,
24 vision layers, 256 px camera -> 64 image tokens, 4 ``vl_self_attention`` layers, a 32-layer DiT,
40-step chunk, 4 Euler steps, 132-dim state / action padding) at ``--groot-scale`` times its widths
(1.0: Cosmos-Reason2-2B's 2048-wide text, 1024-wide vision, the DiT's 32 x 48 heads).

Run: ``python benchmarks/sampler_overhead.py [--device cuda] [--repeats 3] [--policy groot]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deas_vla import Critic, CriticConfig  # noqa: E402
from tests.fixtures.tiny_models import dataset_stats, lerobot_obs, write_tiny_smolvlm  # noqa: E402


def timed(fn: Callable[[], object], repeats: int, device: str) -> float:
    """Median wall time of ``fn`` in seconds after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def params(module: torch.nn.Module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


def shared_vs_naive(
    policy: Any, pre: Any, post: Any, obs: dict[str, Any], shared: Any, naive: Any, repeats: int, device: str
) -> list[str]:
    """One ``predict_action_chunk`` call (with the processors) against best-of-10 through the ``shared``
    and the ``naive`` (``shared_prefix=False``) adapter: the three report lines with their ratios."""

    def one_call() -> None:
        post(policy.predict_action_chunk(pre(dict(obs))))

    t1 = timed(one_call, repeats, device)
    ts = timed(lambda: shared.sample_chunks(obs, 10), repeats, device)
    tn = timed(lambda: naive.sample_chunks(obs, 10), repeats, device)
    return [
        f"  one call              {t1 * 1e3:9.1f} ms",
        f"  best-of-10 shared     {ts * 1e3:9.1f} ms   ratio {ts / t1:5.2f}x one call",
        f"  best-of-10 naive      {tn * 1e3:9.1f} ms   ratio {tn / t1:5.2f}x one call",
    ]


def bench_diffusion(device: str, repeats: int) -> None:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from deas_vla.adapters.lerobot import DiffusionAdapter

    inputs = {"observation.state": (2,), "observation.image": (3, 96, 96)}
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        down_dims=(256, 512, 1024),
        num_inference_steps=10,
        noise_scheduler_type="DDIM",
        pretrained_backbone_weights=None,
        device=device,
    )
    policy = DiffusionPolicy(cfg).to(device).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_stats(inputs, 2))
    obs = lerobot_obs(1, state_dim=2, image_size=96)
    adapter = DiffusionAdapter(policy, preprocessor=pre, postprocessor=post)

    def one_call() -> None:  # one LeRobot decision: fill the observation queue, generate a chunk
        policy.reset()
        post(policy.select_action(pre(dict(obs))))

    t1 = timed(one_call, repeats, device)
    t10 = timed(lambda: adapter.sample_chunks(obs, 10), repeats, device)
    print(
        f"Diffusion (ResNet-18 96 px, U-Net {cfg.down_dims}, {params(policy):.0f}M params, 10 DDIM steps, "
        f"horizon {cfg.horizon}):"
    )
    print(f"  one call            {t1 * 1e3:9.1f} ms")
    print(f"  best-of-10 adapter  {t10 * 1e3:9.1f} ms   ratio {t10 / t1:5.2f}x one call")


def real_smolvlm_sizes(scale: float) -> dict[str, int]:
    def w(x: int, multiple: int) -> int:
        return max(multiple, int(round(x * scale / multiple)) * multiple)

    return {
        "text_hidden": w(960, 15 * 4),  # keep 15 heads with an even head dim
        "text_layers": 32,
        "text_heads": 15,
        "text_kv_heads": 5,
        "text_intermediate": w(2560, 64),
        "vision_hidden": w(768, 12 * 4),
        "vision_layers": 12,
        "vision_heads": 12,
        "vision_intermediate": w(3072, 64),
        "image_size": 512,
        "patch_size": 16,
        "scale_factor": 4,
        "vocab_size": 49280,
    }


def bench_smolvla(device: str, repeats: int, scale: float) -> None:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from deas_vla.adapters.lerobot import FlowMatchingVLAAdapter

    folder = write_tiny_smolvlm(Path(tempfile.mkdtemp(prefix="smolvlm_bench_")), **real_smolvlm_sizes(scale))
    inputs = {"observation.state": (6,), "observation.image": (3, 256, 256)}
    cfg = SmolVLAConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(6,)),
            "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 256, 256)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))},
        vlm_model_name=str(folder),
        load_vlm_weights=False,
        device=device,
    )
    policy = SmolVLAPolicy(cfg).to(device).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_stats(inputs, 6))
    vlm = params(policy.model.vlm_with_expert.vlm.model.text_model) + params(
        policy.model.vlm_with_expert.vlm.model.vision_model
    )
    vlm += params(policy.model.vlm_with_expert.vlm.model.connector)
    expert = params(policy.model.vlm_with_expert.lm_expert)
    obs = lerobot_obs(1, state_dim=6, image_size=256, task=True)
    shared = FlowMatchingVLAAdapter(policy, preprocessor=pre, postprocessor=post)
    naive = FlowMatchingVLAAdapter(policy, shared_prefix=False, preprocessor=pre, postprocessor=post)

    lines = shared_vs_naive(policy, pre, post, obs, shared, naive, repeats, device)
    print(
        f"SmolVLA at {scale:g}x SmolVLM2-500M widths ({cfg.num_vlm_layers} VLM layers, 512 px, chunk "
        f"{cfg.chunk_size}, {cfg.num_steps} steps): VLM {vlm:.0f}M (vision + text in use) vs expert "
        f"{expert:.0f}M params, ratio {vlm / expert:.1f}"
    )
    print("\n".join(lines))


def bench_groot(device: str, repeats: int, scale: float) -> None:
    """LeRobot's GR00T defaults: bf16 autocast on CUDA (``use_bf16``), float32 on CPU."""
    from deas_vla.adapters.lerobot_groot import GrootAdapter
    from tests.fixtures.tiny_groot import groot_obs, make_groot, write_tiny_groot_base, write_tiny_qwen3_vl

    def w(x: int, multiple: int) -> int:
        return max(multiple, int(round(x * scale / multiple)) * multiple)

    bf16 = device.startswith("cuda")
    root = Path(tempfile.mkdtemp(prefix="groot_bench_"))
    hidden = w(2048, 16 * 8)  # 16 heads, head dim a multiple of 8 (mrope sections)
    qwen = write_tiny_qwen3_vl(
        root / "qwen3_vl",
        hidden=hidden,
        layers=16,
        heads=16,
        kv_heads=8,
        intermediate=w(6144, 64),
        vision_hidden=w(1024, 16 * 4),
        vision_depth=24,
        vision_heads=16,
        vision_intermediate=w(4096, 64),
        deepstack=(5, 11, 17),
        patch=16,
        image_size=256,
    )
    head_dim = w(48, 2)
    base = write_tiny_groot_base(
        root / "base",
        qwen,
        state_dim=132,
        action_dim=132,
        action_horizon=40,
        image_size=256,
        hidden_size=w(1024, 32),
        input_embedding_dim=32 * head_dim,
        max_seq_len=1024,
        max_num_embodiments=32,
        num_inference_timesteps=4,
        diffusion_model_cfg={
            "positional_embeddings": None,
            "num_layers": 32,
            "num_attention_heads": 32,
            "attention_head_dim": head_dim,
            "norm_type": "ada_norm",
            "dropout": 0.2,
            "final_dropout": True,
            "output_dim": w(1024, 32),
            "interleave_self_attention": True,
        },
        vl_self_attention_cfg={
            "positional_embeddings": None,
            "num_layers": 4,
            "num_attention_heads": 32,
            "attention_head_dim": hidden // 32,
            "dropout": 0.2,
            "final_dropout": True,
        },
    )
    policy, pre, post = make_groot(
        base, qwen, state_dim=8, action_dim=7, chunk_size=40, image_size=256, device=device, use_bf16=bf16
    )
    policy.to(device)
    model = policy._groot_model
    backbone = params(model.backbone)
    head = params(model.action_head) - params(model.action_head.vlln) - params(model.action_head.vl_self_attention)
    obs = groot_obs(1, state_dim=8, image_size=256)
    shared = GrootAdapter(policy, preprocessor=pre, postprocessor=post)
    naive = GrootAdapter(policy, shared_prefix=False, preprocessor=pre, postprocessor=post)
    tokens = int(pre(dict(obs))["input_ids"].shape[1])

    lines = shared_vs_naive(policy, pre, post, obs, shared, naive, repeats, device)
    print(
        f"GR00T N1.7 (LeRobot groot) at {scale:g}x its widths, {'bf16 autocast' if bf16 else 'float32'} "
        f"({tokens} backbone tokens, chunk "
        f"{shared.chunk_size}, {model.config.num_inference_timesteps} steps): backbone {backbone:.0f}M vs "
        f"action head {head:.0f}M params (+ vlln / vl_self_attention {params(model.action_head) - head:.0f}M)"
    )
    print("\n".join(lines))


def bench_critic(repeats: int) -> None:
    cfg = CriticConfig(
        embedding_dim=64, state_dim=9, action_dim=7, horizon=16, q_hidden=(512,) * 4, num_q=2
    )
    critic = Critic(cfg).eval()
    emb, state, chunks = torch.randn(1, 64), torch.randn(1, 9), torch.randn(1, 10, 16, 7)
    threads = torch.get_num_threads()
    for n in sorted({1, threads}):
        torch.set_num_threads(n)
        times = []
        for _ in range(max(repeats, 300)):
            t0 = time.perf_counter()
            critic.score(emb, state, chunks)
            times.append(time.perf_counter() - t0)
        times = sorted(times[20:])
        print(
            f"Critic score of 10 chunks (2 Q heads x 4 x 512, embedding 64, state 9, H 16, A 7), CPU, {n} "
            f"thread(s): median {statistics.median(times) * 1e3:.3f} ms, min {times[0] * 1e3:.3f} ms"
        )
    torch.set_num_threads(threads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--smolvla-scale", type=float, default=1.0, help="width scale of the SmolVLM sizes")
    parser.add_argument("--groot-scale", type=float, default=0.25, help="width scale of GR00T N1.7's sizes")
    parser.add_argument(
        "--policy",
        nargs="*",
        default=["critic", "diffusion", "smolvla"],
        choices=["critic", "diffusion", "smolvla", "groot"],
        help="what to measure",
    )
    parser.add_argument("--skip", nargs="*", default=[], choices=["diffusion", "smolvla", "critic", "groot"])
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"device {args.device}, torch {torch.__version__}, {torch.get_num_threads()} CPU threads, median of {args.repeats}"
    )
    chosen = [p for p in args.policy if p not in args.skip]
    with torch.no_grad():
        if "critic" in chosen:
            bench_critic(args.repeats)
        if "diffusion" in chosen:
            bench_diffusion(args.device, args.repeats)
        if "smolvla" in chosen:
            bench_smolvla(args.device, args.repeats, args.smolvla_scale)
        if "groot" in chosen:
            bench_groot(args.device, args.repeats, args.groot_scale)


if __name__ == "__main__":
    main()
