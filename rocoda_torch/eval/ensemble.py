"""ACT's temporal ensembling: every step the policy predicts a chunk; the action executed at step t is the
weighted mean of every prediction made for t, the oldest weighted most (weights exp(-k i), i = 0 for the
oldest, k = 0.01 as in ACT)."""

from __future__ import annotations

from collections import deque

import torch

ACT_ENSEMBLE_K = 0.01  # ACT's own


class TemporalEnsembler:
    """Keeps the last `chunk` predictions of a batch of rollouts and returns this step's actions."""

    def __init__(self, chunk: int, k: float = ACT_ENSEMBLE_K) -> None:
        self.chunk = int(chunk)
        self.k = float(k)
        self.history: deque[torch.Tensor] = deque(maxlen=self.chunk)

    def reset(self) -> None:
        self.history.clear()

    def __call__(self, prediction: torch.Tensor) -> torch.Tensor:
        """`prediction` (B, chunk, A) made at this step -> (B, A) actions for this step."""
        if prediction.shape[1] != self.chunk:
            raise ValueError(f"prediction has {prediction.shape[1]} steps, the ensembler {self.chunk}")
        self.history.append(prediction)
        n = len(self.history)
        # history[j] was predicted n-1-j steps ago: its entry for this step is at index n-1-j.
        stacked = torch.stack([self.history[j][:, n - 1 - j] for j in range(n)], 1)  # (B, n, A), oldest first
        weights = torch.exp(-self.k * torch.arange(n, dtype=stacked.dtype, device=stacked.device))
        weights = weights / weights.sum()
        return (stacked * weights[None, :, None]).sum(1)


__all__ = ["ACT_ENSEMBLE_K", "TemporalEnsembler"]
