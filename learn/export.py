"""Export the deterministic actor (observation normalisation included) to TorchScript and ONNX for deployment."""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import nn

from learn.modules import ActorCritic


class DeployedActor(nn.Module):
    """obs (batch, num_obs) -> mean action (batch, num_actions): the normaliser followed by the actor MLP."""

    def __init__(self, policy: ActorCritic):
        super().__init__()
        self.normalizer = copy.deepcopy(policy.obs_normalizer).cpu().eval()
        self.actor = copy.deepcopy(policy.actor).cpu().eval()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.normalizer(obs))


def export_policy(policy: ActorCritic, num_obs: int, out_dir: Path) -> dict[str, Path]:
    """Write ``policy.pt`` (TorchScript) and ``policy.onnx`` (input "obs", output "actions", dynamic batch)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    actor = DeployedActor(policy)
    example = torch.zeros(1, num_obs)
    ts_path, onnx_path = out_dir / "policy.pt", out_dir / "policy.onnx"
    torch.jit.script(actor).save(str(ts_path))
    torch.onnx.export(
        actor,
        (example,),
        str(onnx_path),
        input_names=["obs"],
        output_names=["actions"],
        dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}},
        dynamo=False,
    )
    return {"torchscript": ts_path, "onnx": onnx_path}
