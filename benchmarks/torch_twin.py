"""The PyTorch twin of the VOCAL training step: six ResNet-18 + MLP heads, SupRNC, AdamW.

Benchmark-only code (``vocal_jax`` never imports it): the same work as
:func:`vocal_jax.train.make_train_step`, written the way a PyTorch user would write it, so
``benchmarks/train_step.py --torch`` can time the two side by side; and, for
``benchmarks/predict.py``, the heads in eval mode behind the JAX prediction program's
signature (:class:`TwinPredict`).

Per step, for each of the six independent heads: the batch and its noisy view (2B rows) go
through a ResNet-18 encoder (basic blocks [2, 2, 2, 2], 7×7/2 stem, 3×3/2 max-pool, batch
norm, global average pool, 2 input channels) and the MLP decoder; the loss is the sum over
heads of RNC (τ) + λ · mean |ŷ − y|; each head's gradient is clipped to its own norm; AdamW
(weight decay on kernels only) on a warm-up + cosine schedule. Parameter counts equal the JAX
model's (checked by :func:`parameter_count` against :func:`vocal_jax.models.head_param_count`).

The RNC loss here is vectorised, O(n² log n) like the JAX one: each anchor's row is sorted by
label distance once, the denominators are a cumulative log-sum-exp in that order, and ties
read the cumulative value at the end of their group (``torch.searchsorted``). It is not the
O(n³) loop of the RNC authors' code, which would handicap PyTorch.

>>> import torch
>>> twin = TorchTwin(width=4, decoder=(8, 4), heads=2)
>>> step = make_torch_step(twin, learning_rate=1e-3, warmup_steps=1, total_steps=10)
>>> metrics = step(torch.randn(4, 32, 32, 2), torch.randn(4, 2))
>>> sorted(metrics), bool(torch.isfinite(metrics["loss"]))
(['finite', 'loss'], True)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from vocal_jax import paper

IN_CHANNELS = 2  # (u, v) flow
BN_MOMENTUM = 0.1  # PyTorch convention: Flax's momentum 0.9 keeps 0.9 of the running value
BN_EPSILON = 1e-5
DEFAULT_TEMPERATURE = paper.TEMPERATURE
DEFAULT_L1_WEIGHT = paper.L1_WEIGHT
DEFAULT_SIGMA = paper.AUGMENT_SIGMA
DEFAULT_WEIGHT_DECAY = 1e-4
DEFAULT_GRAD_CLIP = 1.0
FINAL_LR_FRACTION = 0.01  # as vocal_jax.state.make_schedule


class BasicBlock(nn.Module):
    """Two 3×3 convolutions (zero-initialised last BN scale) and a projection when shapes change."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout, BN_EPSILON, BN_MOMENTUM)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout, BN_EPSILON, BN_MOMENTUM)
        nn.init.zeros_(self.bn2.weight)
        self.proj: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.proj = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout, BN_EPSILON, BN_MOMENTUM))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu((x if self.proj is None else self.proj(x)) + y)


class Head(nn.Module):
    """One DoF: ResNet encoder features (N, 8·width) and the decoder's prediction (N,)."""

    def __init__(self, width: int, decoder: Sequence[int], stage_sizes: Sequence[int] = (2, 2, 2, 2)) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(IN_CHANNELS, width, 7, 2, 3, bias=False),
            nn.BatchNorm2d(width, BN_EPSILON, BN_MOMENTUM),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        ]
        cin = width
        for i, blocks in enumerate(stage_sizes):
            for j in range(blocks):
                cout = width * 2**i
                layers.append(BasicBlock(cin, cout, 2 if i > 0 and j == 0 else 1))
                cin = cout
        self.encoder = nn.Sequential(*layers)
        mlp: list[nn.Module] = []
        for units in decoder:
            mlp += [nn.Linear(cin, units), nn.ReLU()]
            cin = units
        self.decoder = nn.Sequential(*mlp, nn.Linear(cin, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.encoder(x).mean(dim=(2, 3))
        return f.float(), self.decoder(f)[:, 0].float()


class TorchTwin(nn.Module):
    """``heads`` independent :class:`Head` modules (NCHW inside, channels-last optional)."""

    def __init__(self, *, width: int = 64, decoder: Sequence[int] = (256, 128), heads: int = 6) -> None:
        super().__init__()
        self.heads = nn.ModuleList(Head(width, decoder) for _ in range(heads))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 2, S, S) → features (H, N, D), predictions (H, N)."""
        outs = [head(x) for head in self.heads]
        return torch.stack([f for f, _ in outs]), torch.stack([p for _, p in outs])


def parameter_count(head: nn.Module, *, part: str | None = None) -> int:
    """Trainable parameters of one head ("encoder" / "decoder" / all)."""
    module = getattr(head, part) if part else head
    return sum(p.numel() for p in module.parameters())


def rnc_loss(features: torch.Tensor, labels: torch.Tensor, *, temperature: float = DEFAULT_TEMPERATURE) -> torch.Tensor:
    """Rank-N-Contrast over n rows, vectorised, O(n² log n); ties are in the denominator.

    Args:
      features: (n, d).
      labels: (n,) or (n, k); L1 label distance.
      temperature: τ.

    Returns:
      The scalar loss (docs/conventions.md §5).
    """
    n = features.shape[0]
    labels = labels.reshape(n, -1)
    logits = -torch.cdist(features, features) / temperature  # (n, n)
    dist = torch.cdist(labels, labels, p=1)
    # The anchor is below every real distance, so it sorts last and is in no denominator.
    eye = torch.eye(n, dtype=torch.bool, device=features.device)
    dist = dist.masked_fill(eye, -1.0)
    dist_sorted, order = torch.sort(dist, dim=1, descending=True)
    s = torch.gather(logits, 1, order)
    cum = torch.logcumsumexp(s, dim=1)
    # Pair (i, j)'s denominator holds every k with d_ik ≥ d_ij: in descending order, the
    # cumulative sum at the last member of j's tie group.
    ascending = -dist_sorted
    last = torch.searchsorted(ascending.contiguous(), ascending.contiguous(), right=True) - 1
    terms = torch.gather(cum, 1, last) - s
    return terms[:, : n - 1].sum() / (n * (n - 1))


def head_losses(features: torch.Tensor, predictions: torch.Tensor, labels: torch.Tensor, *, temperature: float, weight: float) -> torch.Tensor:
    """(H,) SupRNC per head: features (H, n, D), predictions (H, n), labels (n, H)."""
    targets = labels.T
    rnc = torch.stack([rnc_loss(f, y, temperature=temperature) for f, y in zip(features, targets)])
    return rnc + weight * (predictions - targets).abs().mean(dim=1)


def warmup_cosine(*, warmup_steps: int, total_steps: int, final_fraction: float = FINAL_LR_FRACTION) -> Callable[[int], float]:
    """The multiplier of the peak rate at a step: linear warm-up, cosine decay (as optax's)."""
    warmup_steps = min(warmup_steps, max(total_steps - 1, 0))

    def factor(step: int) -> float:
        if step < warmup_steps:
            return step / warmup_steps
        t = min(max(step - warmup_steps, 0) / max(total_steps - warmup_steps, 1), 1.0)
        return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * t))

    return factor


def make_torch_step(
    twin: TorchTwin,
    *,
    learning_rate: float,
    warmup_steps: int,
    total_steps: int,
    weight_decay: float = DEFAULT_WEIGHT_DECAY,
    grad_clip: float = DEFAULT_GRAD_CLIP,
    temperature: float = DEFAULT_TEMPERATURE,
    weight: float = DEFAULT_L1_WEIGHT,
    sigma: float = DEFAULT_SIGMA,
    channels_last: bool = True,
    autocast_dtype: torch.dtype | None = None,
    compile_model: bool = False,
) -> Callable[[torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]:
    """The eager step ``(flow (B, S, S, 2), label (B, H)) → metrics`` (the model trains in place).

    Args:
      twin: the heads (moved to the flow's device by the caller).
      learning_rate, warmup_steps, total_steps: the schedule.
      weight_decay: AdamW decoupled decay on kernels (biases, BN parameters excluded).
      grad_clip: per-head gradient norm limit (0: off).
      temperature, weight, sigma: τ, λ and the view noise σ.
      channels_last: run the convolutions in NHWC memory format (faster with oneDNN / cuDNN).
      autocast_dtype: e.g. ``torch.bfloat16`` for mixed precision (float32 parameters and loss).
      compile_model: wrap the heads' forward in ``torch.compile``.
    """
    decay = [p for p in twin.parameters() if p.ndim > 1]
    no_decay = [p for p in twin.parameters() if p.ndim <= 1]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=learning_rate, betas=(0.9, 0.999), eps=1e-8, foreach=True,
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(warmup_steps=warmup_steps, total_steps=total_steps))
    head_params = [list(h.parameters()) for h in twin.heads]
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    twin.to(memory_format=memory_format)
    forward = torch.compile(twin) if compile_model else twin
    device_type = next(twin.parameters()).device.type

    def step(flow: torch.Tensor, label: torch.Tensor) -> dict[str, torch.Tensor]:
        view = flow + sigma * torch.randn_like(flow)
        x = torch.cat([flow, view]).permute(0, 3, 1, 2).contiguous(memory_format=memory_format)
        labels = torch.cat([label, label])
        with torch.autocast(device_type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None):
            features, predictions = forward(x)
        losses = head_losses(features.float(), predictions.float(), labels, temperature=temperature, weight=weight)
        total = losses.sum()
        opt.zero_grad(set_to_none=True)
        total.backward()
        norms = torch.stack([
            torch.nn.utils.clip_grad_norm_(p, grad_clip, foreach=True) if grad_clip > 0 else torch.nn.utils.get_total_norm([q.grad for q in p])
            for p in head_params
        ])
        # As the JAX step: a non-finite loss or gradient leaves the model unchanged.
        finite = bool(torch.isfinite(total)) and bool(torch.isfinite(norms).all())
        if finite:
            opt.step()
            sched.step()
        return {"loss": total.detach(), "finite": torch.tensor(finite)}

    return step


class TwinPredict:
    """The heads in eval mode as a drop-in for :func:`vocal_jax.inference.make_predict`'s program.

    Called as ``(variables, flow (B, S, S, 2)) → (features (H, B, D), predictions (H, B))``
    (``variables`` unused: the twin holds its own weights), so a loaded run with this as its
    ``predict`` runs the library's whole prediction pipeline on the twin.
    """

    def __init__(self, twin: TorchTwin, *, bf16: bool = False) -> None:
        self.twin = twin.eval().to(memory_format=torch.channels_last)
        self.bf16 = bf16

    def __call__(self, variables: Any, flow: Any) -> tuple[np.ndarray, np.ndarray]:
        # np.array copies: torch refuses to wrap XLA's read-only buffer without a warning.
        x = torch.from_numpy(np.array(flow)).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            features, predictions = self.twin(x)
        return features.float().numpy(), predictions.float().numpy()
