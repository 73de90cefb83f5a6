"""From a robomimic file to a training loop: augmented, validated demos through a DataLoader into a BC model.

Run `rocoda demo` first (it writes rocoda_demo_out/stack_three_source.hdf5), or pass your own file.
"""

import sys

import torch
from torch import nn
from torch.utils.data import DataLoader

from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.transforms import CausalResample, ColorJitter, ProprioNoise, ResizeCrop, SE3Retarget


class TinyPolicy(nn.Module):  # stands in for your ACT / Diffusion Policy / robomimic model
    def __init__(self, state_dim: int, action_dim: int, chunk: int) -> None:
        super().__init__()
        self.vision = nn.Sequential(nn.Conv2d(3, 16, 5, 2), nn.ReLU(), nn.AdaptiveAvgPool2d(4), nn.Flatten())
        self.head = nn.Linear(16 * 16 + state_dim, action_dim * chunk)
        self.shape = (chunk, action_dim)

    def forward(self, batch):
        z = torch.cat((self.vision(batch["observation.images.agentview"]), batch["observation.state"]), 1)
        return self.head(z).view(-1, *self.shape)


def main() -> None:  # the guard matters: the build workers are spawned processes
    source = sys.argv[1] if len(sys.argv) > 1 else "rocoda_demo_out/stack_three_source.hdf5"
    dataset = AugmentedDemoDataset(
        source,
        [
            SE3Retarget(50),
            CausalResample(num_per_episode=1),
            CausalResample(mode="online"),
            ResizeCrop(),
            ColorJitter.for_task("stack_three"),
            ProprioNoise(0.01),
        ],
        cameras=["agentview"],
        obs_horizon=1,
        action_horizon=10,
        layout="lerobot",
        num_build_workers=2,
    )
    loader = DataLoader(dataset, batch_size=32, shuffle=True, num_workers=2, persistent_workers=True)
    state_dim = sum(dataset.stats[k]["mean"].numel() for k in dataset.state_keys)
    policy = TinyPolicy(state_dim, action_dim=7, chunk=10)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for epoch in range(2):
        dataset.set_epoch(epoch)  # new augmentation draws each epoch, the same in any worker
        for step, batch in enumerate(loader):
            loss = ((policy(batch) - batch["action"]) ** 2)[~batch["action_is_pad"]].mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            if step == 20:
                break
        print(f"epoch {epoch}: loss {loss.item():.4f}")


if __name__ == "__main__":
    main()
