"""Throughput of `deas-vla embed` and the critic-training speed-up of the embedding cache, as ratios.

Everything runs in one process on the same machine, with a randomly initialised Idefics3 (SmolVLM)
model written by transformers' own classes and a video dataset written by lerobot itself:

1. frames/s of ``write_embedding_cache`` (sequential PyAV decoding, batched encoder calls) against
   the naive per-frame loop (``LeRobotDataset[i]`` then ``encode_observation`` on one frame), and
   against a per-frame loop over already decoded frames (batching alone);
2. time of one critic update step (``deas_vla.objective.Learner``, AdamW, Polyak target) on cached
   embeddings against the same step that first runs the encoder on the batch's current and
   next frames (frames pre-decoded in memory, which favours the naive way).

``--model small`` (default) is a narrow model that runs in about a minute on 2 CPU cores;
``--model smolvlm-256m`` has SmolVLM-256M's widths and depths (SigLIP 768 x 12 at 512 px, 64 image
tokens; text 576 x 30), random weights and a small vocabulary: use it on a GPU.

    python benchmarks/embed_throughput.py [--model small|tiny|smolvlm-256m] [--device cuda]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

MODELS = {
    # vision (hidden, layers, heads, mlp, image, patch), text (hidden, layers, heads, kv heads, mlp), scale factor
    "tiny": ((32, 2, 2, 64, 32, 8), (32, 2, 2, 2, 64), 2),
    "small": ((192, 4, 3, 768, 64, 16), (256, 4, 4, 2, 1024), 2),
    "smolvlm-256m": ((768, 12, 12, 3072, 512, 16), (576, 30, 9, 3, 1536), 4),
}
CAMERA = "observation.images.front"
WORDS = ["pick", "the", "red", "cube", "open", "drawer", "place", "in", "bowl", "up"]


def write_model(folder: Path, name: str) -> Path:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        Idefics3Config,
        Idefics3ForConditionalGeneration,
        Idefics3ImageProcessor,
        Idefics3Processor,
        PreTrainedTokenizerFast,
    )

    (vh, vl, vheads, vmlp, size, patch), (th, tl, theads, tkv, tmlp), scale = MODELS[name]
    specials = ["<unk>", "<pad>", "<s>", "</s>", "<image>", "<fake_token_around_image>", "<global-img>"]
    specials += ["<end_of_utterance>"] + [f"<row_{i}_col_{j}>" for i in range(1, 7) for j in range(1, 7)]
    vocab = {w: i for i, w in enumerate(specials + WORDS)}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        unk_token="<unk>",
        pad_token="<pad>",
        bos_token="<s>",
        eos_token="</s>",
        additional_special_tokens=specials[4:],
    )
    image_seq_len = (size // patch) ** 2 // scale**2
    processor = Idefics3Processor(
        image_processor=Idefics3ImageProcessor(
            do_image_splitting=False, size={"longest_edge": size}, max_image_size={"longest_edge": size}
        ),
        tokenizer=tok,
        image_seq_len=image_seq_len,
    )
    config = Idefics3Config(
        vision_config=dict(
            hidden_size=vh,
            num_hidden_layers=vl,
            num_attention_heads=vheads,
            intermediate_size=vmlp,
            image_size=size,
            patch_size=patch,
        ),
        text_config=dict(
            model_type="llama",
            hidden_size=th,
            num_hidden_layers=tl,
            num_attention_heads=theads,
            num_key_value_heads=tkv,
            intermediate_size=tmlp,
            vocab_size=len(tok),
            pad_token_id=tok.pad_token_id,
        ),
        scale_factor=scale,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
    )
    torch.manual_seed(0)
    Idefics3ForConditionalGeneration(config).save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


def write_dataset(root: Path, episodes: int, length: int, size: int) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        CAMERA: {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("deas/bench", fps=20, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        for t in range(length):
            img = 127 + 100 * np.sin((xx + 2 * t + 9 * e) / 9.0) * np.cos(yy / 11.0)
            frame = np.stack([img, img[::-1], 255 - img], -1).clip(0, 255).astype(np.uint8)
            ds.add_frame(
                {
                    CAMERA: frame,
                    "observation.state": rng.standard_normal(8).astype(np.float32),
                    "action": rng.uniform(-1, 1, 7).astype(np.float32),
                    "next.reward": np.array([float(t == length - 1)], dtype=np.float32),
                    "task": "pick the red cube",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def timed(fn, repeat: int = 1) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / repeat


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", choices=sorted(MODELS), default="small")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--length", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=32, help="frames per encoder call of `embed`")
    p.add_argument("--loop-frames", type=int, default=48, help="frames timed in the per-frame loops")
    p.add_argument("--critic-batch", type=int, default=64)
    p.add_argument("--critic-steps", type=int, default=5)
    p.add_argument("--device", default=None)
    p.add_argument("--dtype", default=None)
    args = p.parse_args()

    with tempfile.TemporaryDirectory(prefix="deas_embed_bench_") as tmp:
        run(args, Path(tmp))
    return 0


def run(args: argparse.Namespace, tmp: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla import Critic, CriticConfig
    from deas_vla.data.chunks import ChunkIndex
    from deas_vla.data.load import load_rollouts
    from deas_vla.embeddings import load_embedding_cache, write_embedding_cache
    from deas_vla.embeddings.hf import HFEncoder
    from deas_vla.embeddings.video import LeRobotFrames
    from deas_vla.objective import Learner

    image_size = MODELS[args.model][0][4]
    root = write_dataset(tmp / "rollouts", args.episodes, args.length, image_size)
    enc = HFEncoder(
        write_model(tmp / "model", args.model), image_keys=[CAMERA], device=args.device, dtype=args.dtype
    )
    n_params = sum(p.numel() for p in enc._model.parameters()) / 1e6
    frames_total = args.episodes * args.length
    print(
        f"model {args.model} ({n_params:.1f} M params, dim {enc.dim}), {image_size}px camera, "
        f"{frames_total} frames, device {enc.device}, dtype {enc.torch_dtype}, torch threads {torch.get_num_threads()}"
    )

    # ---- 1. embed throughput ------------------------------------------------------------------------
    enc.encode(
        {CAMERA: torch.zeros(2, 3, image_size, image_size, dtype=torch.uint8)}, ["pick"] * 2
    )  # warm up
    t_embed = timed(
        lambda: write_embedding_cache(root, enc, tmp / "cache", batch_size=args.batch_size, progress=False)
    )
    fps_embed = frames_total / t_embed

    ds = LeRobotDataset("deas/bench", root=root)
    n_loop = min(args.loop_frames, frames_total)

    def naive_loop() -> None:
        for i in range(n_loop):
            item = ds[i]
            enc.encode_observation({CAMERA: item[CAMERA], "task": item["task"]})

    fps_naive = n_loop / timed(naive_loop)
    decoded = torch.from_numpy(
        np.concatenate([LeRobotFrames(root).episode_frames(e, CAMERA) for e in range(args.episodes)])
    ).permute(0, 3, 1, 2)

    def decoded_loop() -> None:
        for i in range(n_loop):
            enc.encode({CAMERA: decoded[i : i + 1]}, ["pick the red cube"])

    fps_decoded_loop = n_loop / timed(decoded_loop)
    print(f"embed (batch {args.batch_size}, decode included): {fps_embed:8.1f} frames/s")
    print(f"per-frame loop, LeRobotDataset[i] + encode(1):  {fps_naive:8.1f} frames/s")
    print(f"per-frame loop on decoded frames, encode(1):    {fps_decoded_loop:8.1f} frames/s")
    print(f"ratio embed / LeRobotDataset loop: {fps_embed / fps_naive:.1f}x")
    print(f"ratio embed / decoded per-frame loop: {fps_embed / fps_decoded_loop:.1f}x")

    # ---- 2. critic step: cached embeddings vs encoding the batch every step --------------------------
    rollouts = load_rollouts(root)
    emb, fp = load_embedding_cache(tmp / "cache", rollouts)
    e_t = torch.from_numpy(np.asarray(emb, dtype=np.float32))
    index = ChunkIndex(
        embedding=e_t,
        state=torch.from_numpy(np.array(rollouts.state, dtype=np.float32)),
        action=torch.from_numpy(np.array(rollouts.action, dtype=np.float32)),
        reward=rollouts.reward,
        episode_starts=rollouts.episode_starts,
        episode_lengths=rollouts.episode_lengths,
        terminal=np.ones(rollouts.num_episodes, dtype=bool),
        episodes=np.arange(rollouts.num_episodes),
        horizon=16,
        gamma1=0.9,
        gamma2=0.99,
    )
    critic = Critic(
        CriticConfig(
            embedding_dim=enc.dim,
            state_dim=rollouts.state_dim,
            action_dim=rollouts.action_dim,
            horizon=16,
            v_min=-10.0,
            v_max=0.0,
            embedding_fingerprint=fp,
        )
    )
    learner = Learner(critic, expectile=0.7)
    opt = torch.optim.AdamW([p for p in learner.parameters() if p.requires_grad], lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    tasks = ["pick the red cube"] * args.critic_batch

    def update(batch) -> None:
        loss, _ = learner(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        learner.update_target(0.005)

    def cached_step() -> None:
        update(index.sample(args.critic_batch, generator))

    def encoding_step() -> None:
        idx = torch.randint(len(index), (args.critic_batch,), generator=generator)
        batch = index.gather(idx)
        rows, nxt = index.rows[idx], index.next_rows[idx]
        batch.embedding = enc.encode({CAMERA: decoded[rows]}, tasks).cpu()
        batch.next_embedding = enc.encode({CAMERA: decoded[nxt]}, tasks).cpu()
        update(batch)

    cached_step()
    encoding_step()
    t_cached = timed(cached_step, repeat=max(args.critic_steps * 4, 20))
    t_encoding = timed(encoding_step, repeat=args.critic_steps)
    print(f"critic step on cached embeddings (batch {args.critic_batch}): {t_cached * 1e3:9.2f} ms")
    print(f"critic step encoding current + next frames first:        {t_encoding * 1e3:9.2f} ms")
    print(f"critic-training speed-up from the cache: {t_encoding / t_cached:.0f}x")


if __name__ == "__main__":
    sys.exit(main())
