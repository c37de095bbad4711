"""How many optimizer steps does the tiny planner's language model need to learn to name the held object?

The planners' binding failure (``python -m training binding``: the held object named at chance) is a retrieval: find
the name the facts bind to ``held`` and copy it. This trains a model of the tiny base's text shape
(configs/tiny/model.json: 4 layers, 128 wide, GQA 4/2, head 32; Qwen3's decoder, whose 1-D RoPE is what M-RoPE is on
text) from random weights on that retrieval alone, with nothing else to learn, and reports the step it first names
the held object in 95 % of 200 fresh sequences:

    <name> is <held|on> <filler> <nl>  x 6 facts,  <sep> <filler...>  holding -> <the held name>

one supervised token per sequence, names drawn from 20. ``--prefix N`` puts N filler tokens before the facts (the
planner's facts sit ~200 tokens into its prompt, after the image and the object list).

    python scripts/recall_toy.py --batch 8 --lr 1e-3
"""

from __future__ import annotations

import argparse
import json
import random
import time
from pathlib import Path

import torch
from transformers import Qwen3Config, Qwen3ForCausalLM

ROOT = Path(__file__).resolve().parents[1]
VOCAB, NAMES, FILLER = 64, range(10, 30), range(40, 60)
IS, HELD, ON, HOLDING, SEP, NL = 1, 2, 3, 4, 5, 6


def sample(rng: random.Random, prefix: int) -> list[int]:
    names = rng.sample(list(NAMES), 6)
    held = rng.choice(names)
    seq = [rng.choice(FILLER) for _ in range(prefix)]
    for name in names:
        seq += [name, IS, HELD if name == held else ON, rng.choice(FILLER), NL]
    seq += [SEP] + [rng.choice(FILLER) for _ in range(rng.randrange(5, 30))]
    return seq + [HOLDING, held]


def model_of_the_tiny_base() -> Qwen3ForCausalLM:
    text = json.loads((ROOT / "configs/tiny/model.json").read_text())["text_config"]
    keys = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads",
            "head_dim", "rms_norm_eps")
    return Qwen3ForCausalLM(Qwen3Config(vocab_size=VOCAB, max_position_embeddings=1024, tie_word_embeddings=False,
                                        **{k: text[k] for k in keys}))


@torch.inference_mode()
def accuracy(model, rng: random.Random, prefix: int, n: int = 200) -> float:
    hits = 0
    for _ in range(n):
        seq = sample(rng, prefix)
        hits += int(model(input_ids=torch.tensor([seq[:-1]])).logits[0, -1].argmax()) == seq[-1]
    return hits / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=8, help="sequences per optimizer step (the recipe's is 8)")
    parser.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate, constant")
    parser.add_argument("--steps", type=int, default=3000, help="stop after this many steps")
    parser.add_argument("--prefix", type=int, default=0, help="filler tokens before the facts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng, eval_rng = random.Random(args.seed), random.Random(args.seed + 1)
    model = model_of_the_tiny_base()
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr)
    start, learned_at, acc = time.perf_counter(), None, 0.0
    for step in range(1, args.steps + 1):
        seqs = [sample(rng, args.prefix) for _ in range(args.batch)]
        width = max(map(len, seqs))
        ids = torch.tensor([s + [0] * (width - len(s)) for s in seqs])  # right-padded; the target is never a pad
        labels = torch.full_like(ids, -100)
        for row, s in enumerate(seqs):
            labels[row, len(s) - 1] = s[-1]
        loss = model(input_ids=ids, labels=labels).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 100 == 0:
            acc = accuracy(model, eval_rng, args.prefix)
            print(f"step {step}: loss {loss.item():.3f}, held named {acc:.2f}", flush=True)
            if acc >= 0.95:
                learned_at = step
                break
    print(json.dumps({"batch": args.batch, "lr": args.lr, "prefix": args.prefix, "steps_run": step,
                      "learned_at_step": learned_at, "held_named": acc, "chance": 1 / 6,
                      "wall_s": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
