"""Codebook quality: the Depth-Aware Codebook (CVQ-style anchors) against a plain VQ and against
vector-quantize-pytorch's EMA codebook with dead-code replacement, on the same features.

Features: (a) a Gaussian mixture of 96 anisotropic clusters in 128-d (stands in for depth tokens,
which cluster by scene geometry), (b) the 2×16 tokens per frame of the default-size depth branch
(frozen, seeded ViT + Proj_depth) on synthetic tabletop depth images (a plane with random boxes).
Reports held-out quantisation MSE, perplexity and used codes of 512.

    python bench/bench_codebook.py [--threads 2] [--steps 300]
"""

from __future__ import annotations

import argparse
import platform

import torch

from di2_trl import keys
from di2_trl.modules.codebook import DepthAwareCodebook
from di2_trl.modules.config import CodebookConfig, ModelConfig


def mixture(n: int, g: torch.Generator, dim: int = 128, k: int = 96) -> torch.Tensor:
    gc = torch.Generator().manual_seed(1234)  # the same clusters for train and held-out draws
    centres = torch.randn(k, dim, generator=gc) * 1.5
    scales = torch.rand(k, dim, generator=gc) * 0.4 + 0.05
    weights = torch.rand(k, generator=gc) ** 2
    i = torch.multinomial(weights / weights.sum(), n, replacement=True, generator=g)
    return centres[i] + scales[i] * torch.randn(n, dim, generator=g)


def tabletop_depth(b: int, g: torch.Generator, size: int = 128) -> torch.Tensor:
    y = torch.linspace(0, 1, size).view(size, 1)
    d = (0.6 + 0.8 * y).expand(size, size).repeat(b, 1, 1).clone()
    for i in range(b):
        for _ in range(int(torch.randint(1, 6, (1,), generator=g))):
            x0, y0 = torch.randint(0, size - 24, (2,), generator=g).tolist()
            w, h = torch.randint(8, 24, (2,), generator=g).tolist()
            d[i, y0 : y0 + h, x0 : x0 + w] -= float(torch.rand(1, generator=g)) * 0.3 + 0.05
        d[i, : int(torch.randint(0, 20, (1,), generator=g))] = 30.0  # background: far plane
    return d.unsqueeze(1)


@torch.no_grad()
def depth_tokens(n_frames: int, g: torch.Generator) -> torch.Tensor:
    from di2_trl.policies import build_component, build_vit_encoder

    cfg = ModelConfig()
    torch.manual_seed(0)
    enc = build_vit_encoder(cfg, depth=True)
    proj = build_component("proj_depth", cfg).eval()
    out = []
    for start in range(0, n_frames, 64):
        b = min(64, n_frames - start)
        from tensordict import TensorDict

        td = TensorDict({}, batch_size=[b])
        for c in cfg.cameras:
            td[keys.rgb(c)] = torch.zeros(b, 3, 128, 128, dtype=torch.uint8)
            td[keys.depth(c)] = tabletop_depth(b, g)
        td = enc(td)
        out += [proj(td[keys.vit_depth(c)]).reshape(-1, cfg.width) for c in cfg.cameras]
    return torch.cat(out)


def train_dac(train: torch.Tensor, cfg: CodebookConfig, steps: int, batch: int, g: torch.Generator):
    cb = DepthAwareCodebook(cfg, train.shape[1]).train()
    opt = torch.optim.Adam(cb.parameters(), lr=3e-3)
    for _ in range(steps):
        z = train[torch.randint(len(train), (batch,), generator=g)]
        _, _, loss, _ = cb(z)  # (quantised, indices, VQ loss, stats): the loss forward computed
        opt.zero_grad()
        loss.backward()
        opt.step()
    cb.eval()

    def quantise(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            zq, idx, _ = cb.quantize(z)
        return zq, idx

    return quantise


def train_vqp(train: torch.Tensor, steps: int, batch: int, g: torch.Generator, cosine: bool):
    from vector_quantize_pytorch import VectorQuantize

    vq = VectorQuantize(dim=train.shape[1], codebook_size=512, decay=0.8, commitment_weight=0.25,
                        dead_code_threshold_ratio=0.1, use_cosine_sim=cosine).train()
    for _ in range(steps):
        vq(train[torch.randint(len(train), (batch,), generator=g)].unsqueeze(0))
    vq.eval()

    def quantise(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            _, idx, _ = vq(z.unsqueeze(0))
            idx = idx.reshape(-1)
            codes = vq.codebook.reshape(-1, z.shape[1])
        return codes[idx], idx

    return quantise


def report(name: str, quantise, test: torch.Tensor) -> None:
    zq, idx = quantise(test)
    p = torch.bincount(idx, minlength=512).float() / idx.numel()
    ppl = torch.exp(-(p * torch.log(p + 1e-10)).sum()).item()
    mse = ((zq - test) ** 2).mean().item()
    rel = mse / test.var(0).mean().item()  # 1.0 = as bad as quantising everything to the mean
    used = int((p > 0).sum())
    print(f"  {name:44s} mse {mse:9.3e}  rel.mse {rel:7.4f}  perplexity {ppl:6.1f}  used {used:3d}/512")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()}, torch {torch.__version__}, threads {args.threads}, "
          f"steps {args.steps}, batch {args.batch} tokens, 512 codes")
    g = torch.Generator().manual_seed(0)
    sets = {
        "(a) Gaussian mixture, 96 clusters, 128-d": (mixture(50_000, g), mixture(10_000, g)),
    }
    toks = depth_tokens(args.frames, g)
    perm = torch.randperm(len(toks), generator=g)
    cut = len(toks) * 4 // 5
    sets["(b) default depth-branch tokens, tabletop depth"] = (toks[perm[:cut]], toks[perm[cut:]])
    for title, (train, test) in sets.items():
        print(title, f"(train {len(train)}, held-out {len(test)})")
        for label, cfg in [
            ("DAC cosine probrandom (default)", CodebookConfig()),
            ("DAC cosine closest", CodebookConfig(anchor="closest")),
            ("DAC cosine random (pool)", CodebookConfig(anchor="random")),
            ("DAC l2 probrandom", CodebookConfig(distance="l2")),
            ("plain VQ cosine (no re-init)", CodebookConfig(reinit=False)),
            ("plain VQ l2 (no re-init)", CodebookConfig(distance="l2", reinit=False)),
        ]:
            torch.manual_seed(0)
            report(label, train_dac(train, cfg, args.steps, args.batch, g), test)
        for cosine in (False, True):
            torch.manual_seed(0)
            label = f"vector-quantize-pytorch EMA+dead-code {'cosine' if cosine else 'l2'}"
            report(label, train_vqp(train, args.steps, args.batch, g, cosine), test)


if __name__ == "__main__":
    main()
